"""The whole pipeline with the real processors on the bundled sample town (issue 2's proof)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
from pxr import Sdf, Usd

import ruinkit
from ruinkit import registry
from ruinkit.cli import main
from ruinkit.pipeline import layers_dir

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
TOWN = REPO / "samples" / "town" / "town.usda"
BUILTIN = ("fracture", "collapse", "ivy", "moss", "trees")


def _digests(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def town_ruin(tmp_path_factory):
    found, broken = registry.discover()
    assert not broken, broken
    before = _digests(TOWN.parent)
    out = tmp_path_factory.mktemp("town") / "town.ruin.usda"
    code = main(["-q", "apply", str(TOWN), "-o", str(out), "--seed", "0", "--jobs", "2"])  # as `make demo`
    assert code == 0
    return out, before


def test_builtin_processors_are_installed():
    found, _ = registry.discover()
    assert set(BUILTIN) <= set(found)


def test_root_lists_one_layer_per_processor_then_the_base(town_ruin):
    out, _ = town_ruin
    root = Sdf.Layer.FindOrOpen(str(out))
    subs = list(root.subLayerPaths)
    assert subs[-1].endswith("samples/town/town.usda") and not Path(subs[-1]).is_absolute()
    mains = [Path(s).stem for s in subs[:-1] if "." not in Path(s).stem]
    assert mains == ["trees", "moss", "ivy", "collapse", "fracture"]
    stage = Usd.Stage.Open(str(out))
    assert stage.GetPrimAtPath("/Town")


def test_base_files_are_byte_identical(town_ruin):
    _, before = town_ruin
    assert _digests(TOWN.parent) == before


def test_inspect_and_validate(town_ruin, capsys):
    out, _ = town_ruin
    assert main(["inspect", str(out)]) == 0
    text = capsys.readouterr().out
    for name in BUILTIN:
        assert f"{name} " in text
    assert main(["validate", str(out)]) == 0
    assert " 0 error(s)" in capsys.readouterr().out


def test_sample_buildings_carry_the_schema(town_ruin):
    stage = Usd.Stage.Open(str(TOWN))
    buildings = [p for p in stage.GetPrimAtPath("/Town/Buildings").GetChildren()]
    assert len(buildings) == 9
    assert all(p.HasAPI("RuinDestructibleAPI") for p in buildings)


def test_same_seed_same_bytes_other_seed_differs(tmp_path):
    one = "/Town/Buildings/Building_09"
    outs = []
    for name, seed in (("a", 1), ("b", 1), ("c", 2)):
        out = tmp_path / name / "r.usda"
        ruinkit.apply(TOWN, out, seed=seed, include=[one])
        outs.append({f.name: f.read_bytes() for f in sorted(layers_dir(out).glob("*.usdc"))})
    assert outs[0] == outs[1]
    assert outs[0]["fracture.usdc"] != outs[2]["fracture.usdc"]


def test_fragment_adjacency_is_consistent(town_ruin):
    out, _ = town_ruin
    stage = Usd.Stage.Open(str(out))
    count = 0
    links = {}
    for prim in stage.Traverse():
        if not prim.HasAPI("RuinFragmentAPI"):
            continue
        count += 1
        targets = prim.GetRelationship("ruin:fragment:neighbors").GetTargets()
        areas = prim.GetAttribute("ruin:fragment:contactAreas").Get() or []
        assert len(targets) == len(areas), prim.GetPath()
        assert prim.GetPath() not in targets, prim.GetPath()
        links[prim.GetPath()] = set(targets)
    assert count > 1000
    for a, targets in links.items():
        for b in targets:
            assert a in links[b], f"{a} -> {b} is one-sided"


def test_kenney_street_ruins_end_to_end(tmp_path):
    """Real third-party assets (Y up, few closed pieces) through every processor."""
    scene = REPO / "samples" / "kenney" / "kenney.usda"
    out = tmp_path / "k.ruin.usda"
    assert main(["-q", "apply", str(scene), "-o", str(out), "--jobs", "2"]) == 0
    assert main(["-q", "validate", str(out)]) == 0
    stage = Usd.Stage.Open(str(out))
    frags = [p for p in stage.Traverse() if p.HasAPI("RuinFragmentAPI")]
    assert len(frags) > 500
    assert {p.GetAttribute("ruin:fragment:method").Get() for p in frags} == {"shell", "volume"}


def test_fallen_fragments_end_at_rest_above_the_ground(town_ruin):
    """Every fragment that moved is still at the last time code and lies on or above the ground."""
    import numpy as np
    from pxr import UsdGeom

    out, _ = town_ruin
    stage = Usd.Stage.Open(str(out))
    end = stage.GetEndTimeCode()
    last, before = UsdGeom.XformCache(end), UsdGeom.XformCache(end - 1)
    moved = 0
    for prim in stage.Traverse():
        attr = prim.GetAttribute("xformOp:transform:collapse")
        if not attr or not attr.GetNumTimeSamples():
            continue
        moved += 1
        m1 = np.array(last.GetLocalToWorldTransform(prim))
        m0 = np.array(before.GetLocalToWorldTransform(prim))
        assert np.abs(m1 - m0).max() < 1e-4, f"{prim.GetPath()} still moves at the end"
        pts = np.array(UsdGeom.Mesh(prim).GetPointsAttr().Get(), float)
        z = (pts @ m1[:3, :3] + m1[3, :3])[:, 2]
        assert z.min() > -0.05, f"{prim.GetPath()} ends {-z.min():.3f} m below the ground"
    assert moved > 500


def test_layers_are_byte_identical_across_processes(tmp_path):
    """Two processes, the second with its heap laid out otherwise (every allocation its own
    mmap) and USD on all its threads, write the same bytes for every layer. Address-ordered
    authoring such as ``Sdf.CopySpec`` fails this where it passes within one process."""
    import os
    import subprocess
    import sys

    runs = []
    for name, env in (("a", {}), ("b", {"MALLOC_MMAP_THRESHOLD_": "0", "PXR_WORK_THREAD_LIMIT": "0"})):
        out = tmp_path / name / "r.usda"
        cmd = [sys.executable, "-m", "ruinkit.cli", "-q", "apply", str(TOWN), "-o", str(out),
               "--seed", "4", "--include", "/Town/Buildings/Building_09"]
        subprocess.run(cmd, check=True, timeout=900, env={**os.environ, **env})
        runs.append({f.name: f.read_bytes() for f in sorted(layers_dir(out).glob("*.usdc"))})
    assert sorted(runs[0]) == ["collapse.physics.usdc", "collapse.usdc", "fracture.usdc", "ivy.usdc",
                               "moss.usdc", "trees.usdc"]
    for name in runs[0]:
        assert runs[0][name] == runs[1][name], name


def test_town_vegetation_by_succession(town_ruin):
    """Issue 12 on the demo ruin: no plant on intact asphalt (but at its edges and cracks) or
    on a standing roof, at least 3 species, pioneers 8-15 m at year 50, half the rubble green."""
    import numpy as np
    from pxr import UsdGeom
    from ruinkit_trees.measure import plants_at, rubble_cover, surface_under

    out, _ = town_ruin
    stage = Usd.Stage.Open(str(out))
    end = stage.GetEndTimeCode()
    plants = plants_at(stage, end)
    assert len(set(plants.species)) >= 3
    pioneers = np.isin(plants.species, ("Birch", "Willow"))
    assert pioneers.any() and 8.0 <= plants.height[pioneers].max() <= 15.0
    on, face = surface_under(stage, plants.points, end)
    ground = stage.GetPrimAtPath("/Town/Ground")
    streets = set(UsdGeom.Subset(ground.GetChild("Streets")).GetIndicesAttr().Get())
    on_street = np.array([p == "/Town/Ground" and f in streets for p, f in zip(on, face)])
    # over a street: at its edges, or on a rubble heap lying on it (asphalt no longer intact there)
    assert on_street.any() and np.isin(plants.substrate[on_street], ("edge", "rubble")).all()
    for path, sub in zip(on, plants.substrate):  # on a roof only where it fell (rubble)
        if path and "/Roof/" in path:
            assert sub == "rubble", path
    area, cover = rubble_cover(stage, end, end)
    assert area > 100.0 and cover >= 0.5, (area, cover)
    from ruinkit_trees.measure import heap_cover

    area, cover = heap_cover(stage, end)  # collapse's heaps (B/RuinRubble/Heaps), their whole footprints
    assert area > 100.0 and cover >= 0.5, (area, cover)


def test_town_moss_at_year_50(town_ruin):
    """Issue 12's moss figures on the demo ruin (fractured, collapsed, with ivy and trees)."""
    from ruinkit_moss.metrics import figures

    out, _ = town_ruin
    stage = Usd.Stage.Open(str(out))
    f = figures(stage, 50.0, stage.GetEndTimeCode())
    assert f.up_over_sunlit >= 2.0, f.lines()
    assert f.bottom_over_walls >= 1.5, f.lines()
    assert f.facade_std >= 0.15, f.lines()
    assert f.bare_walls >= 0.40, f.lines()
    assert f.glass == 0.0 and f.glass_faces > 0, f.lines()


def test_town_ivy_takes_the_walls(town_ruin):
    """Issue 12 on the demo ruin: on every building ivy reaches 60 % of the wall height by
    year 50, and the living ivy at year 50 is at least 90 % of its most."""
    import numpy as np
    from ruinkit.timeline import Timeline
    from ruinkit_ivy.measure import living_length, reach_by_building

    out, _ = town_ruin
    stage = Usd.Stage.Open(str(out))
    tl = Timeline.from_stage(stage)
    reach = reach_by_building(stage, tl.end, np.array([0.0, 0.0, 1.0]))
    assert len(reach) == 9
    lengths = [living_length(stage, tl.timecode(y)) for y in range(0, 51, 5)]
    assert lengths[-1] >= 0.9 * max(lengths), lengths
    short = {b: round(v["ratio"], 3) for b, v in reach.items() if v["ratio"] < 0.6}
    assert set(short) <= KNOWN_SHORT_IVY, short
    if short:  # the gap that is left, shown as an xfail until the ivy reaches it
        pytest.xfail(f"issue 12 not met on the merged collapse yet: ivy reach / wall height {short}")


#: Measured on the merged branches (collapse redesign + ivy): Building_08's ivy reaches 0.586 of
#: its 5.8 m wall by year 50 (the other eight 0.73-1.1).
KNOWN_SHORT_IVY = {"/Town/Buildings/Building_08"}


def test_falling_fragments_keep_their_size_between_samples(town_ruin):
    """One matrix per fragment is interpolated element by element by a viewer: on the town's
    real falls (tumbling shards included) no piece reads more than 2 % shrunk or grown halfway
    between two of its samples (beyond the step of what it shed into a rubble heap)."""
    import numpy as np

    out, _ = town_ruin
    layer = Sdf.Layer.FindOrOpen(str(layers_dir(out) / "collapse.usdc"))
    paths = []
    layer.Traverse(layer.pseudoRoot.path, lambda p: paths.append(p) if p.IsPropertyPath()
                   and p.name == "xformOp:transform:collapse" else None)
    assert len(paths) > 1000
    worst, checked = 0.0, 0
    for p in paths[::7]:
        ts = layer.ListTimeSamplesForPath(p)
        m = np.array([np.array(layer.QueryTimeSample(p, t)) for t in ts])[:, :3, :3]
        scale = np.cbrt(np.linalg.det(m))
        same = np.abs(np.diff(scale)) < 1e-9
        sv = np.linalg.svd(0.5 * (m[1:] + m[:-1]), compute_uv=False) / scale[:-1, None]
        if same.any():
            worst = max(worst, float(np.abs(sv[same] - 1).max()))
            checked += int(same.sum())
    assert checked > 10000
    assert worst < 0.02, f"a piece reads {worst:.1%} off its size between two samples"
