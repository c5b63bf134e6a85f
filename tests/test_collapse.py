"""Collapse processor: support graph rules, schedule, physical sanity of the bake, UsdPhysics
layer, determinism and bad input. Scenes are small hand-fractured walls (collapse_scenes.py)
run through ruinkit.apply with the real collapse processor."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

import ruinkit
from pxr import Sdf, Usd, UsdGeom, UsdPhysics

sys.path.insert(0, str(Path(__file__).resolve().parent))
import collapse_scenes as cs  # noqa: E402

from ruinkit.errors import ParameterError, RuinkitError  # noqa: E402
from ruinkit.timeline import Timeline  # noqa: E402
from ruinkit_collapse import graph  # noqa: E402
from ruinkit_collapse.schedule import check_explosions  # noqa: E402

TL = Timeline(years=20.0, seconds=10.0, fps=24.0)
GROUND_TOL = 0.02  # m: collision hulls are 3 mm smaller than the fragments, contacts are soft


def _grid_edges(nx, nz):
    idx = lambda i, k: k * nx + i  # noqa: E731
    e = [(idx(i, k), idx(i + 1, k)) for k in range(nz) for i in range(nx - 1)]
    e += [(idx(i, k), idx(i, k + 1)) for k in range(nz - 1) for i in range(nx)]
    return np.array(e)


def _grid(nx, nz, size=0.5):
    return np.array([[(i + 0.5) * size, 0.0, (k + 0.5) * size] for k in range(nz) for i in range(nx)])


# --- support graph -----------------------------------------------------------------------

def test_wall_hanging_from_one_corner_fragment_is_cut_but_a_column_stands():
    nx, nz = 6, 4
    c, e = _grid(nx, nz), _grid_edges(nx, nz)
    up = np.array([0.0, 0.0, 1.0])
    mass, foot = np.ones(len(c)), np.full(len(c), 0.25)
    alive = np.ones(len(c), bool)
    alive[1:nx] = False  # bottom row gone except the corner: the wall hangs from fragment 0
    anchored = np.zeros(len(c), bool)
    anchored[:nx] = True
    cut = graph.hanging_bonds(alive, anchored, e, np.ones(len(e), bool), c, mass, up, foot)
    assert cut.any()
    _, standing = graph.settle(alive, anchored, e, np.ones(len(e), bool), c, mass, up, np.ones(len(e)),
                               np.ones(len(e)), np.ones(len(e)), foot=foot, rule="hanging")
    assert standing.sum() == 1 and standing[0]
    # a one-fragment-wide column standing on its anchor is in compression: it stays
    col = _grid(1, 5)
    ce = _grid_edges(1, 5)
    anc = np.array([True, False, False, False, False])
    _, standing = graph.settle(np.ones(5, bool), anc, ce, np.ones(len(ce), bool), col, np.ones(5), up,
                               np.ones(len(ce)), np.ones(len(ce)), np.ones(len(ce)), foot=np.full(5, 0.25),
                               rule="hanging")
    assert standing.all()
    # plain reachability would keep the hanging wall
    _, standing = graph.settle(alive, anchored, e, np.ones(len(e), bool), c, mass, up, np.ones(len(e)),
                               np.ones(len(e)), np.ones(len(e)), foot=foot, rule="reach")
    assert standing.sum() == alive.sum()


def test_stress_rule_breaks_overloaded_bonds_and_keeps_a_strong_wall():
    nx, nz = 4, 6
    c, e = _grid(nx, nz), _grid_edges(nx, nz)
    up = np.array([0.0, 0.0, 1.0])
    anchored = np.zeros(len(c), bool)
    anchored[:nx] = True
    mass = np.full(len(c), 100.0)
    areas = np.full(len(e), 0.1)
    alive = np.ones(len(c), bool)
    strong = np.full(len(e), 1e9)
    _, standing = graph.settle(alive, anchored, e, np.ones(len(e), bool), c, mass, up, areas, strong, strong,
                               rule="stress")
    assert standing.all()
    alive[1:nx] = False
    weak = np.full(len(e), 100.0)  # 10 N per bond: cannot carry a 100 kg fragment sideways
    _, standing = graph.settle(alive, anchored, e, np.ones(len(e), bool), c, mass, up, areas, weak, weak * 20,
                               rule="stress")
    assert standing.sum() < alive.sum()


def test_isolated_fragments_are_unsupported_unless_anchored():
    alive = np.ones(3, bool)
    anchored = np.array([True, False, False])
    edges = np.array([[0, 1]])
    s = graph.supported(alive, anchored, edges, np.ones(1, bool))
    assert s.tolist() == [True, True, False]


def test_explosion_list_is_validated():
    assert check_explosions([{"point": [0, 0, 1], "radius": 1, "strength": 2, "year": 3}]) is None
    assert "radius" in check_explosions([{"point": [0, 0, 1], "radius": -1, "year": 3}])
    assert "point" in check_explosions([{"point": [0, 1], "radius": 1, "year": 3}])
    assert "unknown" in check_explosions([{"point": [0, 0, 1], "radius": 1, "year": 3, "power": 1}])
    from ruinkit_collapse import CollapseProcessor

    with pytest.raises(ParameterError, match="explosion 0"):
        ruinkit.params.resolve({"collapse": CollapseProcessor}, {"collapse": {"explosions": [{"point": "x"}]}})
    with pytest.raises(ParameterError, match="density"):
        ruinkit.params.resolve({"collapse": CollapseProcessor}, {"collapse": {"density": 0}})


# --- whole runs on small scenes ---------------------------------------------------------

BLAST = {"decay": 0, "fallYears": -1, "onset": 4.0, "explosions": [{"point": [1.5, 0.0, 0.25], "radius": 0.6, "strength": 3.0,
                                                    "year": 5.0}]}


def _run(tmp_path, parts, settings, up="Z", seed=0, **kw):
    base, frac = cs.write_scene(tmp_path / "scene", parts, up=up, **kw)
    out = tmp_path / "out" / "r.usda"
    cs.apply_prebuilt(base, frac, out, settings, seed=seed, timeline=TL)
    return out, Usd.Stage.Open(str(out))


@pytest.fixture(scope="module")
def blasted(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("blasted")
    out, stage = _run(tmp, [cs.wall(nx=6, nz=5)], BLAST)
    paths = cs.fragment_paths(stage)
    times = np.arange(0, TL.end + 1)
    return out, stage, paths, times, cs.world_points(stage, paths, times)


def test_blast_breaks_fragments_and_unsupported_parts_fall(blasted):
    out, stage, paths, times, pts = blasted
    by = cs.break_years(stage, paths)
    fell = [p for p in paths if by[p] >= 0]
    assert 3 <= len(fell) < len(paths)
    assert all(by[p] == pytest.approx(5.0) for p in fell)
    # fragments that moved have the contract's op order; the others carry no collapse ops
    for p in paths:
        prim = stage.GetPrimAtPath(p)
        ops = list(UsdGeom.Xformable(prim).GetXformOpOrderAttr().Get())
        if by[p] >= 0:
            # one matrix carries the fall (and the shrink of a landing that shed into a heap)
            assert ops == ["xformOp:translate:fracture", "xformOp:transform:collapse"]
            assert prim.GetAttribute("xformOp:transform:collapse").GetNumTimeSamples() >= 2
        else:
            assert ops == ["xformOp:translate:fracture"]
            assert not prim.GetAttribute("xformOp:transform:collapse")
    # nothing moves before the event's time code
    t0 = int(np.floor(TL.timecode(5.0)))
    for p in paths:
        assert np.allclose(pts[p][: t0 + 1], pts[p][0], atol=1e-6)


def test_no_fragment_below_ground_and_speed_bounded(blasted):
    _, stage, paths, times, pts = blasted
    lowest = min(v[:, :, 2].min() for v in pts.values())
    assert lowest > -GROUND_TOL
    centres = np.array([v.mean(axis=1) for v in pts.values()])  # (n, frames, 3)
    speed = np.linalg.norm(np.diff(centres, axis=1), axis=2) * TL.fps
    # thrown at <= 3 m/s x 1.2, fallen from <= 2.5 m: sqrt(3.6^2 + 2 g 2.5) ~ 8 m/s
    assert speed.max() < 9.0


def test_fallen_fragments_come_to_rest_without_interpenetration(blasted):
    _, stage, paths, times, pts = blasted
    by = cs.break_years(stage, paths)
    final = {p: v[-1] for p, v in pts.items()}
    for p in paths:
        if by[p] >= 0:
            assert np.abs(pts[p][-1] - pts[p][-2]).max() < 1e-6  # at rest at the end
    depth = _max_penetration(final)
    assert depth < 0.02


def test_energy_never_grows(tmp_path):
    # the bottom row's middle is pushed out (strength 2.5 m/s): what it held drops
    settings = {"decay": 0, "fallYears": -1, "onset": 2.0, "structure": "hanging",
                "explosions": [{"point": [1.5, 0.0, 0.25], "radius": 0.8, "strength": 2.5, "year": 2.0}]}
    out, stage = _run(tmp_path, [cs.wall(nx=6, nz=4)], settings)
    paths = cs.fragment_paths(stage)
    by = cs.break_years(stage, paths)
    moving = [p for p in paths if by[p] >= 0]
    assert moving
    times = np.arange(0, TL.end + 1)
    pts = cs.world_points(stage, moving, times)
    c = np.array([pts[p].mean(axis=1) for p in moving])  # equal volumes: equal masses
    v = np.diff(c, axis=1) * TL.fps
    ke = 0.5 * (v ** 2).sum(axis=(0, 2))
    pe = 9.81 * c[:, 1:, 2].sum(axis=0)
    e = ke + pe
    k0 = int(np.argmax(ke > 0))  # the first frame of the fall: the throw's energy is in it
    assert ke[k0] > 0
    assert (e[k0:] <= e[k0] + 0.05 * max(abs(e[k0]), 1.0)).all()
    assert e[-1] < e[k0]  # the fall released energy


def test_final_state_is_standing_or_resting_and_nothing_hangs(blasted):
    _, stage, paths, times, pts = blasted
    by = cs.break_years(stage, paths)
    index = {p: i for i, p in enumerate(paths)}
    standing = np.array([by[p] < 0 for p in paths])
    edges = set()
    for p in paths:
        for t in stage.GetPrimAtPath(p).GetRelationship("ruin:fragment:neighbors").GetTargets():
            edges.add(tuple(sorted((index[p], index[str(t)]))))
    edges = np.array(sorted(edges))
    c = np.array([pts[p][0].mean(axis=0) for p in paths])
    anchored = c[:, 2] < 0.3
    ok = graph.supported(standing, anchored, edges, np.ones(len(edges), bool))
    assert (ok == standing).all()
    cut = graph.hanging_bonds(standing, anchored, edges, np.ones(len(edges), bool), c, np.ones(len(c)),
                              np.array([0, 0, 1.0]), np.full(len(c), 0.25))
    assert not cut.any()


def test_same_seed_same_bytes_other_seed_differs(tmp_path):
    settings = {"onset": 3.0, "destruction": 0.3}
    layers = []
    for name, seed in (("a", 1), ("b", 1), ("c", 2)):
        base, frac = cs.write_scene(tmp_path / name / "scene", [cs.wall(nx=5, nz=4)])
        out = tmp_path / name / "out" / "r.usda"
        cs.apply_prebuilt(base, frac, out, settings, seed=seed, timeline=TL)
        d = out.parent / "r_layers"
        layers.append(((d / "collapse.usdc").read_bytes(), (d / "collapse.physics.usdc").read_bytes()))
    assert layers[0] == layers[1]
    assert layers[0][0] != layers[2][0]


def test_small_parts_go_first_and_onset_is_respected(tmp_path):
    wall = cs.wall(nx=6, nz=4)
    window = cs.PartSpec("Window", np.array([[1.5, 0.25, 1.0]]), np.array([[0.2, 0.05, 0.2]]), role="window",
                         category="small")
    settings = {"onset": 6.0, "smallYears": 2.0, "decay": 3.0, "sturdyShare": 0.0}  # not a sturdy one
    out, stage = _run(tmp_path, [wall, window], settings)
    by = cs.break_years(stage, cs.fragment_paths(stage))
    win = [y for p, y in by.items() if "/Window_fragments/" in p]
    walls = [y for p, y in by.items() if "/Wall_fragments/" in p and y >= 0]
    assert win and 6.0 <= win[0] <= 8.0
    assert walls and min(walls) >= win[0] - 1.0  # merged with a wall event at most within mergeYears
    assert all(y >= 6.0 for y in by.values() if y >= 0)


def test_parent_space_bake_with_rotated_scaled_part_on_a_y_up_stage(tmp_path):
    # the part's frame is rotated 90 degrees about up and scaled 2x: the bake is in that frame
    m = np.eye(4)
    m[:3, :3] = np.array([[0, 0, -1], [0, 1, 0], [1, 0, 0]]) * 2.0
    part = cs.wall(nx=4, nz=4, size=0.25, thickness=0.1, up="Y", matrix=m)
    settings = {"decay": 0, "onset": 2.0,
                "explosions": [{"point": [0.0, 0.25, 0.0], "radius": 0.5, "strength": 2.0, "year": 2.0}]}
    out, stage = _run(tmp_path, [part], settings, up="Y")
    paths = cs.fragment_paths(stage)
    by = cs.break_years(stage, paths)
    assert any(y >= 0 for y in by.values())
    pts = cs.world_points(stage, paths, np.arange(0, TL.end + 1))
    assert min(v[:, :, 1].min() for v in pts.values()) > -GROUND_TOL
    fallen = [p for p in paths if by[p] >= 0]
    # rigid motion: the fragment's shape (pairwise distances) is kept in every frame
    for p in fallen:
        d0 = np.linalg.norm(pts[p][0][:, None] - pts[p][0][None], axis=2)
        d1 = np.linalg.norm(pts[p][-1][:, None] - pts[p][-1][None], axis=2)
        # rigid but for the uniform shrink of a fragment that shed into a rubble heap on landing
        s = cs.shed_scale(stage.GetPrimAtPath(p), TL.end)
        assert np.allclose(d0 * s, d1, atol=1e-4)
    # something lies on the ground at the end (within the collision skin)
    assert min(pts[p][-1][:, 1].min() for p in fallen) < 0.02


def test_physics_layer_validates(blasted, assert_valid_usd):
    out, stage, paths, _, _ = blasted
    assert_valid_usd(stage)
    phys = Sdf.Layer.FindOrOpen(str(out.parent / "r_layers" / "collapse.physics.usdc"))
    main = Sdf.Layer.FindOrOpen(str(out.parent / "r_layers" / "collapse.usdc"))
    scenes = [p for p in stage.Traverse() if p.IsA(UsdPhysics.Scene)]
    assert len(scenes) == 1
    joints = [p for p in stage.Traverse() if p.IsA(UsdPhysics.FixedJoint)]
    assert joints
    world_joints = 0
    for j in joints:
        fj = UsdPhysics.FixedJoint(j)
        b0, b1 = fj.GetBody0Rel().GetTargets(), fj.GetBody1Rel().GetTargets()
        assert len(b1) == 1 and stage.GetPrimAtPath(b1[0]).HasAPI(UsdPhysics.RigidBodyAPI)
        if b0:
            assert stage.GetPrimAtPath(b0[0]).HasAPI(UsdPhysics.RigidBodyAPI)
        else:
            world_joints += 1
        assert 0 < fj.GetBreakForceAttr().Get() < np.inf
        if b0:  # both bodies agree on where the joint is (rest pose)
            w = [np.array(UsdGeom.Xformable(stage.GetPrimAtPath(b[0])).ComputeLocalToWorldTransform(
                Usd.TimeCode.Default())).reshape(4, 4) for b in (b0, b1)]
            p0 = np.array(fj.GetLocalPos0Attr().Get()) @ w[0][:3, :3] + w[0][3, :3]
            p1 = np.array(fj.GetLocalPos1Attr().Get()) @ w[1][:3, :3] + w[1][3, :3]
            assert np.allclose(p0, p1, atol=1e-5)
    assert world_joints == 6  # the bottom row is anchored
    for p in paths:
        prim = stage.GetPrimAtPath(p)
        assert prim.HasAPI(UsdPhysics.RigidBodyAPI) and prim.HasAPI(UsdPhysics.CollisionAPI)
        assert prim.HasAPI(UsdPhysics.MassAPI) and UsdPhysics.MassAPI(prim).GetDensityAttr().Get() > 0
        assert UsdPhysics.MeshCollisionAPI(prim).GetApproximationAttr().Get() == "convexHull"
        parent = prim.GetParent()
        while parent and not parent.IsPseudoRoot():
            assert not parent.HasAPI(UsdPhysics.RigidBodyAPI)
            parent = parent.GetParent()
        # each attribute has one owner: breakYear lives in the bake layer only
        spec = phys.GetPrimAtPath(p)
        assert spec is not None and "ruin:fragment:breakYear" not in spec.attributes
    assert any("ruin:fragment:breakYear" in main.GetPrimAtPath(p).attributes for p in paths
               if main.GetPrimAtPath(p))


# --- bad input ----------------------------------------------------------------------------

def test_anchor_zone_that_misses_the_building_is_a_clear_error(tmp_path):
    anchors = [("Far", "box", ((50, 50, 0), (51, 51, 1)))]
    base, frac = cs.write_scene(tmp_path / "s", [cs.wall(nx=3, nz=2)], anchors=anchors)
    layer = Sdf.Layer.FindOrOpen(str(base))
    rel = Sdf.RelationshipSpec(layer.GetPrimAtPath("/World/Far"), "ruin:anchor:targets", custom=False)
    rel.targetPathList.explicitItems = [Sdf.Path("/World/House")]
    layer.Save()
    with pytest.raises(RuinkitError, match="/World/House: no fragment lies in the RuinAnchorAPI"):
        cs.apply_prebuilt(base, frac, tmp_path / "o" / "r.usda", {}, timeline=TL)


def test_anchor_plane_changes_what_is_anchored(tmp_path):
    # a plane at 0.9 m: the fragments reaching below it (two lower rows) are anchored
    anchors = [("Plane", "plane", (0.0, 0.0, 0.9))]
    settings = {"decay": 0, "onset": 2.0,
                "explosions": [{"point": [0.25, 0.0, 0.75], "radius": 0.3, "strength": 0.0, "year": 2.0}]}
    out, stage = _run(tmp_path, [cs.wall(nx=3, nz=3)], settings, anchors=anchors)
    phys = UsdPhysics.FixedJoint
    world = [p for p in stage.Traverse() if p.IsA(phys) and not phys(p).GetBody0Rel().GetTargets()]
    assert len(world) == 6


def test_isolated_fragments_fall_at_the_first_event_and_anchored_ones_stay(tmp_path):
    settings = {"onset": 3.0, "destruction": 0.01}
    out, stage = _run(tmp_path, [cs.wall(nx=3, nz=2)], settings, neighbours=[])
    by = cs.break_years(stage, cs.fragment_paths(stage))
    top = [y for p, y in by.items() if int(p[-4:]) >= 3]
    bottom = [y for p, y in by.items() if int(p[-4:]) < 3]
    # no bond holds them: they are let go at the first event; those that rest on the bottom
    # row do not move and are not flagged (nothing flagged broken that does not move)
    assert all(y >= 3.0 for y in top if y >= 0)
    assert not any(y >= 0 for y in bottom)  # anchored: decay never takes a fragment on the ground
    pts = cs.world_points(stage, list(by), [0.0, TL.end])
    for p, y in by.items():
        if y >= 0:
            assert np.linalg.norm(pts[p][-1] - pts[p][0], axis=1).max() > 0.05


def test_explosion_outside_the_scene_is_ignored_and_reported(tmp_path):
    settings = {"decay": 0, "onset": 2.0,
                "explosions": [{"point": [100, 100, 100], "radius": 1, "strength": 5, "year": 3}]}
    out, stage = _run(tmp_path, [cs.wall(nx=3, nz=2)], settings)
    layer = Sdf.Layer.FindOrOpen(str(out.parent / "r_layers" / "collapse.usdc"))
    assert list(layer.customLayerData["ruinkitCollapse"]["ignoredExplosions"]) == [0]
    assert all(y < 0 for y in cs.break_years(stage, cs.fragment_paths(stage)).values())


def test_explosion_after_the_last_year_is_an_error(tmp_path):
    settings = {"explosions": [{"point": [0, 0, 0], "radius": 1, "year": 99}]}
    with pytest.raises(RuinkitError, match="after the timeline"):
        _run(tmp_path, [cs.wall(nx=2, nz=2)], settings)


def test_huge_strength_keeps_bonds_and_finite_joint_limits(tmp_path):
    settings = dict(BLAST, strength=1e30, structure="stress")
    out, stage = _run(tmp_path, [cs.wall(nx=4, nz=3)], settings)
    joints = [UsdPhysics.FixedJoint(p) for p in stage.Traverse() if p.IsA(UsdPhysics.FixedJoint)]
    assert all(np.isfinite(j.GetBreakForceAttr().Get()) for j in joints)
    by = cs.break_years(stage, cs.fragment_paths(stage))
    assert any(y >= 0 for y in by.values())  # the blast still takes fragments out


# --- helpers ------------------------------------------------------------------------------

def _max_penetration(final: dict) -> float:
    """Deepest overlap between any two convex fragments (separating axis test on hull face
    normals and edge cross products; exact for boxes)."""
    from scipy.spatial import ConvexHull

    hulls = {p: (v, ConvexHull(v).equations[:, :3]) for p, v in final.items()}
    keys = sorted(hulls)
    worst = 0.0
    for a in range(len(keys)):
        va, na = hulls[keys[a]]
        for b in range(a + 1, len(keys)):
            vb, nb = hulls[keys[b]]
            if (va.max(0) < vb.min(0)).any() or (vb.max(0) < va.min(0)).any():
                continue
            ea, eb = _unique_dirs(na), _unique_dirs(nb)
            axes = [*ea, *eb] + [np.cross(x, y) for x in ea for y in eb]
            depth = np.inf
            for ax in axes:
                n = np.linalg.norm(ax)
                if n < 1e-9:
                    continue
                ax = ax / n
                pa, pb = va @ ax, vb @ ax
                depth = min(depth, min(pa.max(), pb.max()) - max(pa.min(), pb.min()))
                if depth <= 0:
                    break
            worst = max(worst, depth)
    return worst


def _unique_dirs(normals):
    out = []
    for n in normals:
        if not any(abs(abs(n @ m) - 1) < 1e-6 for m in out):
            out.append(n)
    return out


def _quads_to_tris(quads):
    return np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])


def test_the_ground_field_never_lies_under_a_tile_whose_edge_falls_between_samples():
    """A tile 0.4 m high whose edge lies between two samples of the 0.2 m field: MuJoCo
    draws the step as a ramp between them, which used to run under the tile's last 10 cm
    (rubble sank up to 0.2 m under what a viewer sees; the Kenney street: 7 fragments).
    The ramp now lies off the tile; a gentle slope is drawn exactly as sampled."""
    from ruinkit_collapse import terrain

    top = np.array([[[-5, -5, 0.4], [1.1, -5, 0.4], [1.1, 5, 0.4], [-5, 5, 0.4]]], float)
    low = np.array([[[1.1, -5, 0.0], [5, -5, 0.0], [5, 5, 0.0], [1.1, 5, 0.0]]], float)
    field = terrain.sample(_quads_to_tris(np.concatenate([top, low])), np.eye(3), (-3, -3), (3, 3), 0.2, 0.0)
    xs = np.linspace(-2.0, 1.1, 311)
    on_tile = terrain.height_at(field, np.stack([xs, np.zeros_like(xs)], 1))
    assert on_tile.min() >= 0.4 - 1e-6  # every point of the tile, its edge included
    far = terrain.height_at(field, np.array([[1.6, 0.0], [2.5, 1.0]]))
    assert np.allclose(far, 0.0)  # the ramp ends within two cells of the step's foot
    # a 30 degree slope: the samples are exact and stay so
    t = np.tan(np.radians(30))
    slope = np.array([[[-5, -5, -5 * t], [5, -5, 5 * t], [5, 5, 5 * t], [-5, 5, -5 * t]]], float)
    field = terrain.sample(_quads_to_tris(slope), np.eye(3), (-3, -3), (3, 3), 0.2, -10.0)
    pts = np.array([[-2.3, 0.7], [0.05, -1.3], [1.9, 2.2]])
    assert np.allclose(terrain.height_at(field, pts), pts[:, 0] * t, atol=1e-5)


def test_the_bake_lifts_a_piece_that_sank_through_the_ground_field_onto_it():
    """A thin sliver falling fast can pass through MuJoCo's height field in one step and sink
    to the plane under it (Kenney: 0.39 m under the tiles). The bake lifts every frame whose
    piece lies under the field onto it, as it always did for the plane; frames above stay."""
    from ruinkit_collapse.core import _above_ground
    from ruinkit_collapse.terrain import Terrain

    field = Terrain(-5.0, -5.0, 0.5, np.full((21, 21), 0.4))
    shape = np.array([[x, y, z] for x in (-0.075, 0.075) for y in (-0.05, 0.05) for z in (-0.01, 0.01)])
    pos = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 0.3], [0.0, 0.0, 0.01]])
    quat = np.repeat([[1.0, 0.0, 0.0, 0.0]], 3, axis=0)
    up = np.array([0.0, 0.0, 1.0])
    lifted = _above_ground(shape, pos, quat, up, 0.0, field)
    assert lifted[0] == pytest.approx(pos[0])  # in the air: as it was
    assert lifted[1:, 2] == pytest.approx([0.41, 0.41])  # its lowest face on the field (0.4)
    assert _above_ground(shape, pos, quat, up, 0.0)[2, 2] == pytest.approx(0.01)  # no field: the plane only


def test_island_falls_rigidly_and_breaks_on_a_hard_impact():
    from ruinkit_collapse.simulate import Body, SimSettings, fall

    box = np.array([[x, y, z] for x in (-.25, .25) for y in (-.1, .1) for z in (-.25, .25)], float)
    pos = np.array([[0.0, 0, 3.0], [0.5, 0, 3.0], [1.0, 0, 3.0]])
    rot = np.repeat(np.eye(3)[None], 3, axis=0)
    up = np.array([0, 0, 1.0])
    island = [Body(np.arange(3))]
    tough = fall([box] * 3, pos, rot, island, np.zeros(0, np.int64), 0.0, up, SimSettings(break_speed=1e9))
    assert tough.splits == 0
    for k in range(len(tough.pos[0])):  # one rigid body: the fragments keep their distances
        assert np.linalg.norm(tough.pos[0][k] - tough.pos[2][k]) == pytest.approx(1.0, abs=1e-6)
    brittle = fall([box] * 3, pos, rot, island, np.zeros(0, np.int64), 0.0, up, SimSettings(break_speed=2.0))
    assert brittle.splits >= 1  # landing from 3 m (7 m/s) is a hard impact
    for f in (tough, brittle):
        assert f.at_rest
        assert all(p[-1][2] > 0.05 for p in f.pos.values())


def test_a_fall_larger_than_the_pool_falls_in_waves_onto_each_other(monkeypatch):
    """More bodies than the pool holds: the fall goes in waves, the pool stops growing at its
    cap (each compile costs about the square of its bodies), and a later wave lands on the
    earlier one instead of passing through it."""
    from ruinkit_collapse import simulate
    from ruinkit_collapse.simulate import BlockWorld, Body, SimSettings

    monkeypatch.setattr(simulate, "POOL_SINGLES", 4)
    box = np.array([[x, y, z] for x in (-.2, .2) for y in (-.2, .2) for z in (-.2, .2)], float)
    n = 10  # a column of boxes 0.6 m apart: the lowest four fall first
    pos = np.array([[0.0, 0.0, 0.5 + 0.6 * k] for k in range(n)])
    rot = np.repeat(np.eye(3)[None], n, axis=0)
    world = BlockWorld([box] * n, pos, np.array([0, 0, 1.0]), 0.0, SimSettings(max_seconds=4.0))
    assert world._waves([1] * n) == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9]]
    f = world.fall(pos, rot, [Body(np.array([i])) for i in range(n)], np.zeros(n, bool))
    assert sorted(f.pos) == list(range(n))
    assert sum(1 for c in world.caps if c == 1) <= 4
    tops = np.array([f.pos[i][-1][2] for i in range(n)])
    assert tops.min() > 0.15  # on the ground, not in it
    # ten boxes cannot all lie in one layer on a 0.4 m footprint column: later waves rest on
    # earlier ones (a box on a box has its centre about 0.6 m up)
    assert tops.max() > 0.45
    assert f.at_rest


def test_refitting_the_moved_statics_gives_the_tree_a_full_refit_gives():
    """The world body's bounding-volume tree refitted for a few moved statics (their leaves
    and the nodes above) is the tree refitted whole, and every box holds its geoms."""
    from ruinkit_collapse.simulate import BlockWorld, SimSettings

    rng = np.random.default_rng(3)
    box = np.array([[x, y, z] for x in (-.2, .2) for y in (-.1, .1) for z in (-.3, .3)], float)
    n = 200
    pos = rng.uniform(-10, 10, (n, 3)) + [0, 0, 12]
    world = BlockWorld([box] * n, pos, np.array([0, 0, 1.0]), 0.0, SimSettings())
    moved = np.array([3, 50, 51, 199])
    new_pos = pos.copy()
    new_pos[moved] += rng.uniform(-30, 30, (len(moved), 3))
    rot = np.repeat(np.eye(3)[None], n, axis=0)
    world._place_statics(moved, new_pos, rot)
    m = world.model
    nodes = slice(m.body_bvhadr[0], m.body_bvhadr[0] + m.body_bvhnum[0])
    world._refit(0, np.zeros(3), np.eye(3), geoms=world.sgeom[moved])
    part = m.bvh_aabb[nodes].copy()
    world._refit(0, np.zeros(3), np.eye(3))
    np.testing.assert_allclose(part, m.bvh_aabb[nodes], atol=1e-12)
    assert not np.allclose(part[0], np.zeros(6))


def test_rotation_matrices_to_quaternions_match_scipy_and_stay_in_one_hemisphere():
    from scipy.spatial.transform import Rotation

    from ruinkit_collapse.core import _matrix_quat_all
    from ruinkit_collapse.simulate import quat_of_matrix

    r = Rotation.random(500, random_state=2)
    mats = np.concatenate([np.eye(3)[None], r.as_matrix()])
    ref = np.concatenate([[[0, 0, 0, 1.0]], r.as_quat()])[:, [3, 0, 1, 2]]
    q = quat_of_matrix(mats)
    assert np.allclose(np.abs((q * ref).sum(1)), 1.0)  # the same rotations
    path = Rotation.from_rotvec(np.linspace(0, 3 * np.pi, 90)[:, None] * [0, 0, 1.0]).as_matrix()
    qs = _matrix_quat_all(path)
    assert ((qs[1:] * qs[:-1]).sum(1) > 0).all()  # a turn of 540 degrees: no flip between samples


def test_part_strength_multiplies_the_joint_break_force(tmp_path):
    a = cs.wall("WallA", nx=2, nz=1, origin=(0, 0, 0))
    b = cs.wall("WallB", nx=2, nz=1, origin=(0, 1.0, 0), authored={"strength": 4.0})
    out, stage = _run(tmp_path, [a, b], {"decay": 0})
    forces = {}
    for p in stage.Traverse():
        if p.IsA(UsdPhysics.FixedJoint):
            j = UsdPhysics.FixedJoint(p)
            if j.GetBody0Rel().GetTargets():
                part = str(j.GetBody0Rel().GetTargets()[0]).split("/")[3]
                forces[part] = j.GetBreakForceAttr().Get()
    assert forces["WallB_fragments"] == pytest.approx(4.0 * forces["WallA_fragments"], rel=1e-5)


def test_schema_impact_point_is_a_blast_at_the_onset(tmp_path):
    w = cs.wall(nx=6, nz=4, authored={"impactPoint": (2.25, 0.0, 1.25), "impactRadius": 0.3})
    out, stage = _run(tmp_path, [w], {"decay": 0, "onset": 7.0})
    by = cs.break_years(stage, cs.fragment_paths(stage))
    hit = [p for p, y in by.items() if y >= 0]
    assert hit and all(by[p] == pytest.approx(7.0) for p in hit)
    assert "/World/House/Wall_fragments/frag_0016" in hit  # the fragment centred on the point


def test_the_fall_matrix_is_what_translate_then_orient_then_scale_compose_to():
    """One xformOp:transform:collapse per fragment stands for [translate, orient, scale] (what a
    viewer then reads is one attribute a frame, not three): the same matrix USD composes."""
    from pxr import Gf

    from ruinkit_collapse import author

    rng = np.random.default_rng(3)
    q = rng.normal(size=(5, 4))
    q /= np.linalg.norm(q, axis=1)[:, None]
    d = rng.normal(size=(5, 3))
    mats = author.matrices(d, q)
    times, shrunk = author.with_shed(np.arange(5.0), mats, 3.0, 0.8, 0.0)
    assert times.tolist() == [0.0, 1.0, 2.0, 3.0 - 1e-3, 3.0, 4.0]
    stage = Usd.Stage.CreateInMemory()
    for k in range(5):
        x = UsdGeom.Xform.Define(stage, f"/f{k}")
        x.AddTranslateOp(opSuffix="collapse").Set(Gf.Vec3d(*d[k]))
        x.AddOrientOp(UsdGeom.XformOp.PrecisionDouble, opSuffix="collapse").Set(Gf.Quatd(*q[k]))
        x.AddScaleOp(opSuffix="rubble").Set(Gf.Vec3f(0.8 if k >= 3 else 1.0))
        ref = np.array(x.GetLocalTransformation())
        assert np.allclose(shrunk[list(times).index(float(k))], ref, atol=1e-6)
    # just before the landing the piece is whole, at the pose a viewer reads there
    assert np.allclose(shrunk[3], mats[2] + (1 - 1e-3) * (mats[3] - mats[2]))


def test_a_tumbling_fragment_keeps_its_size_between_samples(blasted):
    """A viewer interpolates a matrix element by element: the samples are dense enough in turn
    (author.MAX_TURN) that halfway between two of them no fallen piece reads more than 2 % shrunk
    or grown (beyond its shed)."""
    out, stage, paths, _, _ = blasted
    checked = worst = 0
    for p in paths:
        attr = stage.GetPrimAtPath(p).GetAttribute("xformOp:transform:collapse")
        if not attr:
            continue
        times = attr.GetTimeSamples()
        for t0, t1 in zip(times[:-1], times[1:]):
            a, b = np.array(attr.Get(t0))[:3, :3], np.array(attr.Get(t1))[:3, :3]
            s0, s1 = np.cbrt(np.linalg.det(a)), np.cbrt(np.linalg.det(b))
            if abs(s0 - s1) > 1e-9:
                continue  # the step of a shed
            sv = np.linalg.svd(np.array(attr.Get(0.5 * (t0 + t1)))[:3, :3], compute_uv=False) / s0
            worst = max(worst, float(np.abs(sv - 1).max()))
            checked += 1
    assert checked > 20
    assert worst < 0.02, worst


def test_a_spinning_piece_is_densified_until_it_keeps_its_size_between_samples():
    """A piece spinning 0.06 rad a frame, sampled every 8th frame, would read 2.9 % shrunk
    halfway between samples; densified, under 2 %, with no sample where none is needed."""
    from ruinkit_collapse import author

    frames = np.arange(0, 60, 8)
    angle = 0.06 * frames
    axis = np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8])
    q = np.column_stack([np.cos(angle / 2), np.sin(angle / 2)[:, None] * axis])
    d = np.zeros((len(frames), 3))

    def worst(m):
        mid = 0.5 * (m[1:, :3, :3] + m[:-1, :3, :3])
        return float(np.abs(np.linalg.svd(mid, compute_uv=False) - 1).max())

    assert worst(author.matrices(d, q)) > 0.025
    times, disp, quat = author.densify(frames.astype(float), d, q)
    assert worst(author.matrices(disp, quat)) < 0.02
    assert len(times) == 2 * len(frames) - 1  # 0.48 rad steps: one sample inside each
    still = author.densify(np.arange(3.0), np.zeros((3, 3)), np.tile([1.0, 0, 0, 0], (3, 1)))[0]
    assert still.tolist() == [0.0, 1.0, 2.0]


def test_a_flip_between_two_samples_is_slerped_into_the_matrix_track():
    """A tumbling shard can turn by nearly pi between two samples; interpolated element by
    element its matrix would pass through a flat sliver. densify adds slerped samples (what USD
    showed between two quaternion samples), so it keeps its size within 2 %."""
    from ruinkit_collapse import author

    a = 3.0
    q = np.array([[1.0, 0, 0, 0], [np.cos(a / 2), 0, np.sin(a / 2), 0], [np.cos(a / 2), 0, np.sin(a / 2), 0]])
    d = np.array([[0.0, 0, 0], [0, 0, -1.0], [0, 0, -1.0]])
    t = np.array([10.0, 10.04, 11.0])
    times, disp, quat = author.densify(t, d, q)
    assert times[0] == 10.0 and times[-1] == 11.0 and 10.04 in times and (np.diff(times) > 0).all()
    assert len(times) == 2 + int(np.ceil(a / author.MAX_TURN))
    m = author.matrices(disp, quat)
    fine = np.linspace(0, 1, 9)[:, None, None]
    between = (m[:-1, None] * (1 - fine[None]) + m[1:, None] * fine[None]).reshape(-1, 4, 4)
    sv = np.linalg.svd(between[:, :3, :3], compute_uv=False)
    assert np.abs(sv - 1).max() < 0.02
    # the rotation reached at the simulated frame is the simulated one, and the path is the short arc
    assert np.allclose(m[list(times).index(10.04)], author.matrices(d[1:2], q[1:2])[0])
    raw = author.matrices(d, q)
    assert np.linalg.svd(0.5 * (raw[0, :3, :3] + raw[1, :3, :3]), compute_uv=False).min() < 0.1
