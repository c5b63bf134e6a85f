"""Rubble heaps: a hand-fractured house run through the real collapse; heaps gather where its
rubble comes to rest, grow monotonically with what falls there, hold exactly the volume the
landed fragments shed, and the stage validates."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom

sys.path.insert(0, str(Path(__file__).resolve().parent))
import collapse_scenes as cs  # noqa: E402
from test_collapse_decay import TL50, _house_parts  # noqa: E402

from ruinkit.validation import validate_stage  # noqa: E402
from ruinkit_collapse import rubble  # noqa: E402

HEAPS = "/World/House/RuinRubble/Heaps"


@pytest.fixture(scope="module")
def house(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rubble")
    base, frac = cs.write_scene(tmp / "scene", _house_parts())
    out = tmp / "out" / "r.usda"
    cs.apply_prebuilt(base, frac, out, {"onset": 2.0, "durabilityFrom": 0.8, "durabilityTo": 0.8}, seed=3,
                      timeline=TL50)
    return Usd.Stage.Open(str(out))


def _heaps(stage):
    prim = stage.GetPrimAtPath(HEAPS)
    assert prim and prim.IsA(UsdGeom.PointInstancer)
    return UsdGeom.PointInstancer(prim)


def _times(attr):
    return attr.GetTimeSamples()


def test_shed_share_follows_the_impact():
    assert rubble.shed_share(0.0, 0.1, 0.4) == pytest.approx(0.1)
    assert rubble.shed_share(6.0, 0.1, 0.4) == pytest.approx(0.25)
    assert rubble.shed_share(50.0, 0.1, 0.4) == pytest.approx(0.4)
    assert rubble.radius_m(np.pi / 2 * rubble.ASPECT) == pytest.approx(1.0)


def test_a_fragment_that_falls_again_sheds_where_it_finally_lies():
    """Its hardest landing sets how much it sheds; the dust lies where its last fall ends (a
    piece resting on something that fell later came down with its dust)."""
    from types import SimpleNamespace

    from ruinkit_collapse.core import Motion

    cube = np.array([[x, y, z] for x in (-.5, .5) for y in (-.5, .5) for z in (-.5, .5)], float)
    ident = np.tile([1.0, 0, 0, 0], (3, 1))
    hard = Motion(10.0, np.array([[0, 0, 20.0], [0, 0, 12.0], [0, 0, 12.0]]), ident)  # a 8 m drop, stops dead
    soft = Motion(30.0, np.array([[0, 0, 12.0], [3, 0, 6.0], [6, 0, 0.5]]), ident)
    task = SimpleNamespace(up=[0, 0, 1.0], shapes=[cube], volume=[1.0], part=[0])
    result = SimpleNamespace(motions={0: [hard, soft]})
    got = rubble.landings(task, result, ["brick"], 24.0, 1.0, lambda m: m.year * 10.0, 0.05, 0.3)
    assert len(got) == 1
    assert got[0].shed == pytest.approx(0.3)  # the hard landing's share
    np.testing.assert_allclose(got[0].pos, [6, 0, 0.5])  # where it lies at the end
    assert got[0].bottom == pytest.approx(0.0)
    assert got[0].time == pytest.approx(300.0)


def test_heaps_grow_monotonically_and_hold_what_the_fragments_shed(house):
    pi = _heaps(house)
    prim = pi.GetPrim()
    n = prim.GetAttribute("ruin:rubble:heapCount").Get()
    assert n >= 2
    assert len(pi.GetProtoIndicesAttr().Get()) == n * (1 + rubble.STONES)
    vol_attr = prim.GetAttribute("ruin:rubble:volume")
    rad_attr = prim.GetAttribute("ruin:rubble:radius")
    times = _times(vol_attr)
    assert len(times) >= 3
    vols = np.array([np.asarray(vol_attr.Get(t)) for t in times])
    rads = np.array([np.asarray(rad_attr.Get(t)) for t in times])
    assert (np.diff(vols, axis=0) >= -1e-7).all() and (np.diff(rads, axis=0) >= -1e-7).all()
    assert vols[0].sum() == 0 and (vols[-1] > 0).all()  # nothing before the first landing; all grew
    # the mound instance's scale is the heap radius
    scales = np.asarray(pi.GetScalesAttr().Get(times[-1]))[:: 1 + rubble.STONES, 0]
    assert scales == pytest.approx(rads[-1], rel=1e-5)
    # volume is conserved: what the heaps hold is what the fragments lost
    lost = 0.0
    for p in cs.fragment_paths(house):
        f = house.GetPrimAtPath(p)
        s = cs.shed_scale(f, TL50.end)
        if s == pytest.approx(1.0, abs=1e-9):
            continue
        xf = UsdGeom.Xformable(f.GetParent()).ComputeLocalToWorldTransform(Usd.TimeCode.Default())
        det = abs(np.linalg.det(np.array(xf).reshape(4, 4)[:3, :3]))
        lost += f.GetAttribute("ruin:fragment:volume").Get() * det * (1 - s ** 3)
        assert 0.6 ** (1 / 3) - 1e-6 <= s <= 0.9 ** (1 / 3) + 1e-6  # shed between shedMin and shedMax
        assert cs.shed_scale(f, 0) == pytest.approx(1.0, abs=1e-9)  # whole until it lands
    assert lost > 0
    assert vols[-1].sum() == pytest.approx(lost, rel=1e-4)


def test_heaps_lie_where_the_rubble_rests(house):
    pi = _heaps(house)
    end = TL50.end
    n = pi.GetPrim().GetAttribute("ruin:rubble:heapCount").Get()
    centres = np.asarray(pi.GetPositionsAttr().Get(end))[:: 1 + rubble.STONES]
    assert len(centres) == n
    shed = [p for p in cs.fragment_paths(house) if cs.shed_scale(house.GetPrimAtPath(p), end) < 1 - 1e-9]
    rest = cs.world_points(house, shed, [end])
    rest_c = np.array([v[0].mean(axis=0) for v in rest.values()])
    lows = np.array([v[0][:, 2].min() for v in rest.values()])
    cell = lambda p: tuple(np.floor(np.asarray(p)[:2] / 2.0).astype(int).tolist())  # heapSize 2 m  # noqa: E731
    cells = [cell(rc) for rc in rest_c]
    for c in centres:  # every heap has shed rubble resting in its cell, and stands on the lowest of it
        mine = np.array([k == cell(c) for k in cells])
        assert mine.any()
        low = lows[mine].min()
        if low <= 0.3:
            assert abs(c[2]) < 1e-4  # on the ground
        else:  # on what that rubble lies on (its bottom rose a little when it shed)
            assert low - 0.06 <= c[2] <= low + 1e-3
    # every shed fragment feeds the heap of its cell (none shed into nowhere)
    assert set(cells) <= {cell(c) for c in centres}
    # heaps on the ground stand on it (the scene's ground is at height 0)
    assert (np.abs(centres[:, 2]) < 1e-4).sum() >= 1


def test_the_ruin_with_heaps_validates(house):
    findings = [f for f in validate_stage(house) if f.severity == "error"]
    assert not findings, [str(f) for f in findings]
    layer = house.GetPrimAtPath(HEAPS).GetPrimStack()[0].layer
    assert layer.GetPrimAtPath("/World/House/RuinMaterials").specifier == Sdf.SpecifierDef
    # every relationship of the heaps points inside the building
    for prim in Usd.PrimRange(house.GetPrimAtPath("/World/House/RuinRubble")):
        for rel in prim.GetRelationships():
            for t in rel.GetTargets():
                assert str(t).startswith("/World/House/"), (prim.GetPath(), t)


def test_same_landings_same_bytes():
    def layer_of(seed):
        lay = Sdf.Layer.CreateAnonymous(".usda")
        lands = [rubble.Landing(k, 10.0 + 3 * k, np.array([0.3 * k, 0.2 * k, 0.1]), 0.0, 0.2, 0.01 * (k + 1),
                                ("brick", "concrete", None)[k % 3]) for k in range(9)]
        heaps = rubble.gather(lands, np.array([0.0, 0.0, 1.0]), 0.0, 1.0, 0.3)
        rubble.write_heaps(lay, "/World/B", heaps, np.array([0.0, 0.0, 1.0]), 2, 1.0, np.eye(4), 0.0,
                           np.random.default_rng(seed))
        return lay.ExportToString()
    assert layer_of(4) == layer_of(4)
    assert layer_of(4) != layer_of(5)
