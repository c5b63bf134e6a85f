"""Shared test scenes. The reusable fixtures live in ruinkit.testing (a pytest11 plugin)."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


def write_small_town(path: Path, up: str = "Z", buildings: int = 2) -> Path:
    """A tiny scene: a ground plane and ``buildings`` box houses with walls and a door."""
    import ruinkit  # noqa: F401
    from pxr import Usd, UsdGeom

    path.parent.mkdir(parents=True, exist_ok=True)
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, up)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    world = UsdGeom.Xform.Define(stage, "/World").GetPrim()
    stage.SetDefaultPrim(world)

    def box(p, lo, hi):
        x0, y0, z0 = lo
        x1, y1, z1 = hi
        pts = [(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0),
               (x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)]
        if up == "Y":
            pts = [(x, z, -y) for x, y, z in pts]
        m = UsdGeom.Mesh.Define(stage, p)
        m.CreatePointsAttr(pts)
        m.CreateFaceVertexCountsAttr([4] * 6)
        m.CreateFaceVertexIndicesAttr([0, 3, 2, 1, 4, 5, 6, 7, 0, 1, 5, 4, 1, 2, 6, 5, 2, 3, 7, 6, 3, 0, 4, 7])
        return m

    box("/World/Ground", (-20, -20, -0.1), (20, 20, 0))
    for i in range(buildings):
        x = i * 8.0
        UsdGeom.Xform.Define(stage, f"/World/House_{i}")
        box(f"/World/House_{i}/Wall_South", (x, 0, 0), (x + 5, 0.3, 3))
        box(f"/World/House_{i}/Wall_North", (x, 4.7, 0), (x + 5, 5, 3))
        box(f"/World/House_{i}/Roof", (x, 0, 3), (x + 5, 5, 3.3))
        box(f"/World/House_{i}/Door", (x + 2, -0.05, 0), (x + 3, 0.05, 2))
    box("/World/Bench", (0, -5, 0), (1.5, -4.5, 0.5))
    stage.GetRootLayer().Save()
    return path


@pytest.fixture
def small_town(tmp_path) -> Path:
    return write_small_town(tmp_path / "scene" / "town.usda")
