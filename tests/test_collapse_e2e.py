"""Collapse over the real fracture processor's output (installed entry points, ruinkit.apply)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

import ruinkit
from pxr import Sdf, Usd, UsdPhysics

sys.path.insert(0, str(Path(__file__).resolve().parent))
import collapse_scenes as cs  # noqa: E402

from ruinkit.timeline import Timeline  # noqa: E402

TL = Timeline(years=20.0, seconds=10.0, fps=24.0)


@pytest.fixture(scope="module")
def house(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("house")
    front = cs.wall("Wall_Front", nx=1, nz=1, size=3.0, thickness=0.25)
    front.half = np.array([[2.0, 0.125, 1.25]])
    front.centres = np.array([[2.0, 0.0, 1.25]])
    door = cs.PartSpec("Door", np.array([[1.0, -0.2, 0.6]]), np.array([[0.4, 0.05, 0.6]]), role="door",
                       category="small")
    base, _ = cs.write_scene(tmp / "scene", [front, door])
    out = tmp / "out" / "r.usda"
    res = ruinkit.apply(base, out, only=["fracture", "collapse"], seed=3, timeline=TL,
                        settings={"fracture": {"fragmentSize": 0.45},
                                  "collapse": {"onset": 2.0}})
    return out, Usd.Stage.Open(str(out)), res


def test_real_fragments_fall_and_rest_above_the_ground(house):
    out, stage, res = house
    assert [s.processor for s in res.steps] == ["fracture", "collapse"]
    paths = cs.fragment_paths(stage)
    assert len(paths) >= 10
    by = cs.break_years(stage, paths)
    fell = [p for p in paths if by[p] >= 0]
    assert fell and len(fell) < len(paths)
    door = [y for p, y in by.items() if "/Door_fragments/" in p]
    assert door and all(2.0 <= y <= 5.0 for y in door)  # small parts go in the first smallYears
    pts = cs.world_points(stage, fell, np.arange(0, TL.end + 1))
    assert min(v[:, :, 2].min() for v in pts.values()) > -0.03
    for p in fell:
        assert np.abs(pts[p][-1] - pts[p][-2]).max() < 1e-6


def test_real_fragments_physics_layer_is_valid(house, assert_valid_usd):
    out, stage, _ = house
    assert_valid_usd(stage)
    joints = [UsdPhysics.FixedJoint(p) for p in stage.Traverse() if p.IsA(UsdPhysics.FixedJoint)]
    assert joints
    for j in joints:
        for rel in (j.GetBody0Rel(), j.GetBody1Rel()):
            for t in rel.GetTargets():
                assert stage.GetPrimAtPath(t).HasAPI(UsdPhysics.RigidBodyAPI)
    phys = Sdf.Layer.FindOrOpen(str(out.parent / "r_layers" / "collapse.physics.usdc"))
    assert phys is not None and phys.GetPrimAtPath("/World/RuinPhysics/PhysicsScene")
