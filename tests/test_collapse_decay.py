"""Collapse decay model and the ruin metrics: the order real buildings fail in, and a small
hand-fractured house run through the real collapse that must read as a ruin at year 50
(measured with ruinkit_collapse.metrics, the same code benchmarks/bench_collapse.py prints)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from pxr import Usd

sys.path.insert(0, str(Path(__file__).resolve().parent))
import collapse_scenes as cs  # noqa: E402

from ruinkit.timeline import Timeline  # noqa: E402
from ruinkit_collapse import decay, metrics  # noqa: E402

TL50 = Timeline(years=50.0, seconds=10.0, fps=24.0)
UP = np.array([0.0, 0.0, 1.0])


def _house_parts(length=3.0, storey=1.5, storeys=2):
    """Four walls of 0.5 m boxes, a floor slab between the storeys and a flat roof on top."""
    h = storey * storeys
    nz = int(round(h / 0.5))
    front = cs.wall("WallFront", nx=6, nz=nz, origin=(0.0, 0.1, 0.0))
    back = cs.wall("WallBack", nx=6, nz=nz, origin=(0.0, length - 0.1, 0.0))
    inner = length - 0.4
    ny = 5
    sy = inner / ny
    side = []
    for name, x in (("WallLeft", 0.1), ("WallRight", length - 0.1)):
        c = np.array([[x, 0.2 + (j + 0.5) * sy, (k + 0.5) * 0.5] for k in range(nz) for j in range(ny)])
        side.append(cs.PartSpec(name, c, np.tile([0.1, sy / 2, 0.25], (len(c), 1))))
    nf = 4
    sf = inner / nf
    fc = np.array([[0.2 + (i + 0.5) * sf, 0.2 + (j + 0.5) * sf, storey] for j in range(nf) for i in range(nf)])
    floor = cs.PartSpec("Floor", fc, np.tile([sf / 2, sf / 2, 0.1], (len(fc), 1)), role="floor")
    nr = 5
    sr = length / nr
    rc = np.array([[(i + 0.5) * sr, (j + 0.5) * sr, h + 0.1] for j in range(nr) for i in range(nr)])
    roof = cs.PartSpec("Roof", rc, np.tile([sr / 2, sr / 2, 0.1], (len(rc), 1)), role="roof")
    return [front, back] + side + [floor, roof]


def test_failure_order_roof_then_floors_then_walls_from_the_top():
    rng = np.random.default_rng(0)
    # one column of wall fragments (0..4 m), a floor at 2 m, a roof at 4 m
    centres = np.array([[0, 0, z + 0.25] for z in np.arange(0, 4, 0.5)] + [[1, 0, 2.0], [1, 0, 4.1]], float)
    tops = centres[:, 2] + 0.25
    part = np.array([0] * 8 + [1, 2])
    anchored = np.zeros(10, bool)
    anchored[0] = True
    years, whole = decay.failure_years(rng, 5.0, 200.0, centres, tops, part, ["wall", "floor", "roof"],
                                       ["masonry", "timber", "timber"], np.ones(3), 1.0, UP, anchored)
    assert whole[8] and whole[9] and not whole[:8].any()
    assert years[9] < years[8]  # the roof gives way before the floor
    assert years[9] <= years[1:8].min()  # walls crumble once the roof is gone
    assert np.isinf(years[0])  # a fragment on the ground never crumbles on its own
    # from the top down, on average (the outline is jagged, not level)
    assert np.corrcoef(tops[1:8], years[1:8])[0, 1] < -0.8


def test_concrete_lasts_longer_than_masonry_and_rate_zero_never_decays():
    centres = np.array([[x, 0, z + 0.25] for z in np.arange(0, 6, 0.5) for x in np.arange(0, 4, 0.5)], float)
    tops = centres[:, 2] + 0.25
    part = np.zeros(len(centres), int)
    anchored = centres[:, 2] < 0.3
    got = {}
    for mat in ("masonry", "concrete", "timber"):
        y, _ = decay.failure_years(np.random.default_rng(1), 0.0, 1e4, centres, tops, part, ["wall"], [mat],
                                   np.ones(1), 1.0, UP, anchored)
        got[mat] = np.median(y[~anchored])
    assert got["timber"] < got["masonry"] < got["concrete"]
    y, _ = decay.failure_years(np.random.default_rng(1), 0.0, 1e4, centres, tops, part, ["wall"], ["masonry"],
                               np.zeros(1), 1.0, UP, anchored)
    assert np.isinf(y).all()


def _gable_house(storeys=1):
    """A 12 m facade of 0.5 m wall fragments, ``storeys`` x 3 m high, each storey its own part,
    with a 3 m gable triangle on its middle 4 m (another part), and a timber roof."""
    rows = []
    for k in range(storeys):
        rows += [(x, z, k) for z in np.arange(3.0 * k, 3.0 * (k + 1), 0.5) for x in np.arange(0.25, 12.0, 0.5)]
    head = 3.0 * storeys
    rows += [(x, z, storeys) for z in np.arange(head, head + 3.0, 0.5) for x in np.arange(4.25, 8.0, 0.5)
             if z - head < 3.0 - 1.5 * abs(x - 6.0)]
    centres = np.array([[x, 0.0, z + 0.25] for x, z, _ in rows] + [[6.0, 3.0, head + 0.5]], float)
    part = np.array([k for _, _, k in rows] + [storeys + 1])
    roles = ["wall"] * (storeys + 1) + ["roof"]
    return centres, centres[:, 2] + 0.25, part, roles, centres[:, 2] < 0.3


def test_walls_crumble_from_their_own_heads():
    """The eaves-high wall beside a gable starts at its own head, not the gable's peak, and a
    lower storey's wall waits under the storey above it."""
    centres, tops, part, roles, anchored = _gable_house(storeys=2)
    y, _ = decay.failure_years(np.random.default_rng(2), 0.0, 1e4, centres, tops, part, roles,
                               ["masonry"] * 3 + ["timber"], np.ones(4), 1.0, UP, anchored)
    x = centres[:, 0]
    eaves_top = (part == 1) & (tops == 6.0) & ((x < 3.0) | (x > 9.0))  # the upper storey's head, beside the gable
    upper_f0 = (part == 0) & (tops == 3.0)  # the ground storey's top row, under the upper storey
    peak = (part == 2) & (tops >= tops[part == 2].max() - 0.5)
    opened = y[-1]  # the roof
    # head of the eaves wall: gone within the unevenness and corner years of the opening
    assert np.median(y[eaves_top]) - opened < decay.JAG_YEARS + decay.CORNER_YEARS
    assert np.median(y[peak]) - opened < decay.JAG_YEARS + decay.CORNER_YEARS
    # 3 m below the upper storey's head (1.6 m per decade): about 19 years later, not at once
    assert np.median(y[upper_f0]) - np.median(y[eaves_top]) > 12.0


def test_a_small_house_is_not_all_corner(monkeypatch):
    """The corners of a 6 m house brace only its last 1.5 m (a quarter of its width, not the
    3 m a large building's do): 2 m from a corner its walls crumble as early as in the middle."""
    centres = np.array([[x, 0, z + 0.25] for z in np.arange(0, 3, 0.5) for x in np.arange(0.25, 6.0, 0.5)]
                       + [[x, 6.0, z + 0.25] for z in np.arange(0, 3, 0.5) for x in np.arange(0.25, 6.0, 0.5)]
                       + [[3.0, 3.0, 3.5]], float)
    part = np.array([0] * (len(centres) - 1) + [1])
    anchored = centres[:, 2] < 0.3

    def years():
        return decay.failure_years(np.random.default_rng(4), 0.0, 1e4, centres, centres[:, 2] + 0.25, part,
                                   ["wall", "roof"], ["masonry", "timber"], np.ones(2), 1.0, UP, anchored)[0][:-1]

    small = years()
    monkeypatch.setattr(decay, "CORNER_SHARE", 100.0)  # every building braced 3 m from its corners
    braced = years()
    x = centres[:-1, 0]
    free = ~anchored[:-1]
    shoulder = free & (np.abs(x - 1.75) < 0.01)  # 1.5 m from the outermost fragments' centres
    tip = free & (np.abs(x - 0.25) < 0.01)
    # 3 m of bracing delayed the shoulder by half of CORNER_YEARS; a quarter of the width does not
    assert np.allclose(braced[shoulder] - small[shoulder], 0.5 * decay.CORNER_YEARS)
    assert np.allclose(braced[tip], small[tip])  # the corner itself is braced either way


def test_material_classes_from_names():
    assert decay.material_class("BrickDark") == "masonry"
    assert decay.material_class("PlasterOchre") == "masonry"
    assert decay.material_class("Concrete") == "concrete"
    assert decay.material_class("WoodPainted") == "timber"
    assert decay.material_class("Glass") == "glass"
    assert decay.material_class("Foo") is None
    assert decay.structural_class("roof", "masonry", "masonry") == "timber"  # tiles on rafters
    assert decay.structural_class("floor", "concrete", "concrete") == "concrete"
    assert decay.structural_class("wall", "concrete", "masonry") == "concrete"


@pytest.fixture(scope="module")
def house(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("house")
    base, frac = cs.write_scene(tmp / "scene", _house_parts())
    out = tmp / "out" / "r.usda"
    cs.apply_prebuilt(base, frac, out, {"onset": 2.0, "durabilityFrom": 0.8, "durabilityTo": 0.8, "sturdyShare": 0.0}, seed=3,
                      timeline=TL50)
    stage = Usd.Stage.Open(str(out))
    return out, stage, metrics.measure(stage)


def test_small_house_is_a_roofless_shell_at_year_50(house):
    _, _, m = house
    b = m["buildings"]["/World/House"]
    assert b["roofMoved"] >= 0.5
    assert b["topFloorMoved"] >= 0.3
    assert b["outlineStd"] >= 0.3  # a 3 m house: walls crumbled unevenly
    assert b["stuckShare"] <= 0.10  # flagged broken but never moved
    assert b["underGround"] == 0 and b["far"] == 0


def test_fragments_the_scene_built_into_the_ground_are_not_counted_under_it(house):
    """A kit that sinks its buildings' feet into the ground (Kenney's tiles: 0.4 m) has
    standing fragments under the ground surface from the start. They are the scene's, not
    the ruin's: counted as ``embedded``; ``underGround`` counts only fragments that moved."""
    from pxr import UsdGeom

    out, stage, m = house
    assert all(b["embedded"] == 0 for b in m["buildings"].values())
    raised = Usd.Stage.Open(str(out))
    raised.SetEditTarget(raised.GetSessionLayer())
    ground = UsdGeom.Mesh(raised.GetPrimAtPath("/World/Ground"))
    pts = np.asarray(ground.GetPointsAttr().Get(), float)
    pts[:, 2] = 0.3  # the ground now covers every wall's first 30 cm
    ground.GetPointsAttr().Set([tuple(p) for p in pts])
    b = metrics.measure(raised)["buildings"]["/World/House"]
    paths = cs.fragment_paths(raised)
    pos = cs.world_points(raised, paths, [0.0, TL50.end])
    still = [p for p in paths if np.linalg.norm(pos[p][1] - pos[p][0], axis=1).max() < 0.05]
    sunk = [p for p in still if pos[p][1][:, 2].min() < 0.28]
    assert b["embedded"] == len(sunk) > 0
    assert b["underGround"] > 0  # the rubble lying on the old ground, 30 cm under the new one
    assert b["underGround"] + b["embedded"] <= len(paths)


def test_falls_fit_the_timeline_nothing_hangs_in_the_air(house):
    _, _, m = house
    assert m["window"] == pytest.approx(0.2 * 4.0)  # fallYears x maxFallSeconds
    assert m["airborneMax"] <= 0.02


def test_decay_keeps_going_to_the_end(house):
    # not only up to a fixed share by year 30: by year 50 this small house (durability 0.8)
    # is razed to its bottom course, the fragments on the ground (anchored), and the walls
    # were still crumbling after year 25
    out, stage, m = house
    from pxr import Sdf

    by = [float(p.GetAttribute("ruin:fragment:breakYear").Get()) for p in stage.Traverse()
          if p.GetAttribute("ruin:fragment:breakYear").HasAuthoredValue()]
    assert by and max(by) > 25.0
    info = dict(Sdf.Layer.FindOrOpen(str(out.parent / "r_layers" / "collapse.usdc")).customLayerData["ruinkitCollapse"])
    bottom = 6 + 6 + 5 + 5  # the walls' lowest row
    assert dict(info["buildings"]["/World/House"])["standing"] == bottom


def test_metrics_before_anything_fell(house):
    _, stage, _ = house
    m = metrics.measure(stage, year=1.0)
    b = m["buildings"]["/World/House"]
    assert b["roofMoved"] == 0.0 and b["topFloorMoved"] == 0.0 and b["broke"] == 0
    assert b["outlineStd"] < 0.05  # intact walls: a level top


def test_a_one_storey_house_has_no_top_floor_to_measure(tmp_path):
    """Its only floor is a slab on the ground, which cannot fall: the top-floor metric is
    None (not 0 %), so the summary counts only buildings with a floor above the ground."""
    parts = [p for p in _house_parts(storeys=1) if p.role != "floor"]
    inner = 3.0 - 0.4
    fc = np.array([[0.2 + (i + 0.5) * inner / 4, 0.2 + (j + 0.5) * inner / 4, 0.1] for j in range(4) for i in range(4)])
    parts.append(cs.PartSpec("Slab", fc, np.tile([inner / 8, inner / 8, 0.1], (len(fc), 1)), role="floor"))
    base, frac = cs.write_scene(tmp_path / "scene", parts)
    out = tmp_path / "out" / "r.usda"
    cs.apply_prebuilt(base, frac, out, {"onset": 2.0, "durabilityFrom": 0.8, "durabilityTo": 0.8, "sturdyShare": 0.0},
                      seed=3, timeline=TL50)
    m = metrics.measure(Usd.Stage.Open(str(out)))
    b = m["buildings"]["/World/House"]
    assert b["topFloorMoved"] is None and b["roofMoved"] >= 0.5
    assert metrics.summary(m)["topFloor30"] == "0/0"


def _moved(parts, dx, building):
    for p in parts:
        p.centres = p.centres + np.array([dx, 0.0, 0.0])
        p.building = building
    return parts


@pytest.fixture(scope="module")
def block(tmp_path_factory):
    from pxr import Sdf

    # two houses 0.4 m apart and a third 20 m away: the first two share a physics world
    tmp = tmp_path_factory.mktemp("block")
    parts = _house_parts() + _moved(_house_parts(), 3.4, "Neighbour") + _moved(_house_parts(), 23.0, "Far")
    base, frac = cs.write_scene(tmp / "scene", parts)
    out = tmp / "out" / "r.usda"
    cs.apply_prebuilt(base, frac, out, {"onset": 2.0}, seed=5, timeline=TL50)
    info = dict(Sdf.Layer.FindOrOpen(str(out.parent / "r_layers" / "collapse.usdc"))
                .customLayerData["ruinkitCollapse"])
    return info, metrics.measure(Usd.Stage.Open(str(out)))


def test_neighbours_collapse_in_one_world(block):
    info, m = block
    worlds = {k: dict(v)["world"] for k, v in dict(info["buildings"]).items()}
    assert worlds["/World/House"] == worlds["/World/Neighbour"] != worlds["/World/Far"]
    for b in m["buildings"].values():
        assert b["broke"] > 0
        assert b["underGround"] == 0 and b["far"] == 0
    assert m["airborneMax"] <= 0.02


def test_rubble_never_ends_inside_a_neighbour(block):
    _, m = block
    assert all(b["inOther"] == 0 for b in m["buildings"].values())
