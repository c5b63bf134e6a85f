"""Encapsulation (issue 14): one ruined building referenced alone into another stage keeps its
look — its material bindings, its ivy and its vegetation — because everything that belongs
to it lives under it and every relationship of its content points inside it.

A ruin of the sample town with one building ruined (building_08, coarse fragments, every
processor) is written once with shards (the layout a city gets) and once without; each is
referenced as ``ruin.usda</Town/Buildings/Building_08>`` into a new stage.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from pxr import Sdf, Usd, UsdGeom, UsdShade

import ruinkit

REPO = Path(__file__).resolve().parents[1]
TOWN = REPO / "samples" / "town" / "town.usda"
B = "/Town/Buildings/Building_08"
SETTINGS = {"fracture": {"fragmentSize": 1.5}}


@pytest.fixture(scope="module", params=["block", "none"])
def ruin(request, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp(f"enc-{request.param}") / "ruin.usda"
    ruinkit.apply(TOWN, out, include=[B], settings=SETTINGS, seed=2, shards=request.param)
    return out


def _alone(ruin: Path) -> Usd.Stage:
    layer = Sdf.Layer.CreateAnonymous("alone.usda")
    stage = Usd.Stage.Open(layer)
    UsdGeom.SetStageUpAxis(stage, "Z")
    prim = stage.DefinePrim("/Alone", "Xform")
    prim.GetReferences().AddReference(str(ruin), B)
    return stage


def _drawn(stage: Usd.Stage, root: str, type_name: str) -> list[str]:
    top = stage.GetPrimAtPath(root)
    return sorted(str(p.GetPath())[len(root):] for p in Usd.PrimRange(top)
                  if p.GetTypeName() == type_name and UsdGeom.Imageable(p).ComputeVisibility() != "invisible")


def test_one_building_referenced_alone_keeps_its_bindings_ivy_and_vegetation(ruin):
    full = Usd.Stage.Open(str(ruin))
    alone = _alone(ruin)
    # the ruin gave the building ivy and vegetation (else there is nothing to keep)
    ivy = _drawn(full, B, "BasisCurves")
    assert ivy, "no ivy under the building in the full ruin: ivy is not encapsulated under it"
    assert _drawn(alone, "/Alone", "BasisCurves") == ivy
    vegetation = [p for p in Usd.PrimRange(full.GetPrimAtPath(B)) if "RuinVegetation" in str(p.GetPath())]
    assert vegetation, "no RuinVegetation under the building in the full ruin"
    assert _drawn(alone, "/Alone", "Mesh") == _drawn(full, B, "Mesh")
    # every relationship target of the building's content resolves inside it
    outside = []
    for prim in Usd.PrimRange(alone.GetPrimAtPath("/Alone")):
        for rel in prim.GetRelationships():
            for t in rel.GetForwardedTargets():
                if not t.HasPrefix("/Alone") or not (alone.GetPrimAtPath(t.GetPrimPath())):
                    outside.append(f"{rel.GetPath()} -> {t}")
    assert not outside, f"{len(outside)} targets leave the building, e.g. {outside[:5]}"
    # and each drawn prim is bound to the material it has in the ruin
    unbound = []
    for prim in Usd.PrimRange(full.GetPrimAtPath(B)):
        if not prim.IsA(UsdGeom.Gprim):
            continue
        mat, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
        if not mat:
            continue
        twin = alone.GetPrimAtPath("/Alone" + str(prim.GetPath())[len(B):])
        got, _ = UsdShade.MaterialBindingAPI(twin).ComputeBoundMaterial()
        if not got or str(got.GetPath())[len("/Alone"):] != str(mat.GetPath())[len(B):]:
            unbound.append(str(prim.GetPath()))
    assert not unbound, f"{len(unbound)} prims lose their material alone, e.g. {unbound[:5]}"
