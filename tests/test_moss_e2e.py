"""Moss and trees after the real fracture and collapse processors, on the tiny test town."""

from __future__ import annotations

import numpy as np
import pytest

import ruinkit
from pxr import Usd, UsdGeom, UsdShade
from ruinkit.preview import moss_mask
from ruinkit_moss.processor import is_glass
from conftest import write_small_town


@pytest.fixture(scope="module")
def ruin(tmp_path_factory):
    base = tmp_path_factory.mktemp("moss_e2e")
    scene = write_small_town(base / "s" / "town.usda")
    out = base / "o" / "town.ruin.usda"
    result = ruinkit.apply(scene, out, only=["fracture", "collapse", "moss", "trees"])
    assert [s.processor for s in result.steps][-2:] == ["moss", "trees"]
    return Usd.Stage.Open(str(out))


def _fragments(stage):
    return [p for p in stage.Traverse() if p.HasAPI("RuinFragmentAPI")]


def _break_year(prim):
    v = prim.GetAttribute("ruin:fragment:breakYear").Get()
    return float(v) if v is not None and v >= 0 else np.inf


@pytest.mark.slow
def test_fragments_gather_moss_monotonically(ruin):
    frags = _fragments(ruin)
    assert frags
    times = np.linspace(0.0, ruin.GetEndTimeCode(), 11)
    for prim in frags:
        if is_glass(UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()[0] or None):
            continue  # glass takes no moss
        assert prim.GetAttribute(moss_mask.START), prim.GetPath()
        # the mask is static: fragments stay cheap to play
        assert not prim.GetAttribute(moss_mask.START).ValueMightBeTimeVarying()
        f = np.array([moss_mask.prim_coverage(prim, t) for t in times])
        assert f.shape[1] == len(UsdGeom.Mesh(prim).GetFaceVertexIndicesAttr().Get())
        assert f.min() >= 0 and f.max() <= 1 and (np.diff(f, axis=0) >= 0).all()
        mat = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()[0]
        assert "/RuinMaterials/Moss_" in str(mat.GetPath())
        building = str(mat.GetPath()).split("/RuinMaterials/")[0]
        assert str(prim.GetPath()).startswith(building + "/")  # its moss material lives under its building


@pytest.mark.slow
def test_no_plant_inside_what_stands_at_its_birth(ruin):
    cache0 = UsdGeom.BBoxCache(0.0, [UsdGeom.Tokens.default_])
    boxes = []
    for prim in _fragments(ruin):
        r = cache0.ComputeWorldBound(prim).ComputeAlignedRange()
        boxes.append((np.array(r.GetMin()) + 0.02, np.array(r.GetMax()) - 0.02, _break_year(prim)))
    falls = [b for *_, b in boxes if np.isfinite(b)]
    assert falls, "collapse broke nothing: the rubble path is not exercised"
    from ruinkit_trees.measure import plants_at  # the Meadow, Shrubs and Trees instancers

    plants = plants_at(ruin, ruin.GetEndTimeCode())
    pos, birth = plants.points, plants.birth
    assert len(pos) > 50
    # a plant in a fragment's bounding box is checked against the solid itself (a Voronoi
    # cell's box holds points that are not in it)
    import trimesh
    from ruinkit_trees.measure import _world_tris

    for prim, (lo, hi, by) in zip(_fragments(ruin), boxes):
        inside = (pos > lo).all(axis=1) & (pos < hi).all(axis=1) & (birth < by)
        if inside.any():
            t = _world_tris(prim, 0.0)
            solid = trimesh.Trimesh(vertices=t.reshape(-1, 3), faces=np.arange(len(t) * 3).reshape(-1, 3))
            solid.merge_vertices()
            assert not solid.contains(pos[inside]).any(), prim.GetPath()
    rubble = plants.substrate == "rubble"
    if rubble.any():  # plants on fallen fragments, born after the first fall
        assert (birth[rubble] >= min(falls)).all()
