"""Builders of hostile inputs for tests/test_hostile*.py: odd meshes, stages and crafted files."""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: Settings that keep every real processor to a fraction of a second on one small building.
CHEAP = {"ivy": {"rootsPerBuilding": 1, "maxLength": 0.5, "maxNodes": 2000},
         "moss": {"occlusionRays": 1, "bake": False, "tileSize": 8},
         "collapse": {"maxFallSeconds": 0.2},
         "fracture": {"maxFragments": 8},
         "trees": {"maxInstances": 20}}


def mesh_scene(path: Path, points, counts, indices, *, mpu: float = 1.0, up: str = "Z",
               xform=None, extra=None) -> Path:
    """A ground plane and one building ``/World/House`` whose ``Wall`` is the given mesh.

    Values are authored as given (no validation): that is the point.
    """
    import ruinkit  # noqa: F401
    from pxr import Gf, Usd, UsdGeom, Vt

    path.parent.mkdir(parents=True, exist_ok=True)
    stage = Usd.Stage.CreateNew(str(path))
    stage.SetMetadata("upAxis", up)
    stage.SetMetadata("metersPerUnit", float(mpu))
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    ground = UsdGeom.Mesh.Define(stage, "/World/Ground")
    ground.CreatePointsAttr([(-10, -10, 0), (10, -10, 0), (10, 10, 0), (-10, 10, 0)])
    ground.CreateFaceVertexCountsAttr([4])
    ground.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    house = UsdGeom.Xform.Define(stage, "/World/House")
    if xform is not None:
        house.AddTransformOp().Set(Gf.Matrix4d(*[float(v) for v in np.asarray(xform, float).ravel()]))
    wall = UsdGeom.Mesh.Define(stage, "/World/House/Wall")
    wall.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(points, np.float32).reshape(-1, 3)))
    wall.CreateFaceVertexCountsAttr(Vt.IntArray([int(c) for c in counts]))
    wall.CreateFaceVertexIndicesAttr(Vt.IntArray([int(i) for i in indices]))
    if extra is not None:
        extra(stage)
    stage.GetRootLayer().Save()
    return path


def box(lo=(0, 0, 0), hi=(4, 0.3, 3)):
    """Points, counts and indices of a closed box (outward quads)."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    pts = [(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0),
           (x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)]
    idx = [0, 3, 2, 1, 4, 5, 6, 7, 0, 1, 5, 4, 1, 2, 6, 5, 2, 3, 7, 6, 3, 0, 4, 7]
    return pts, [4] * 6, idx


# Crafted text files (OpenUSD's recursive parsers; issue #4215's pattern).
def nested_dicts(n: int) -> str:
    return "#usda 1.0\n(\n customLayerData = {\n" + "dictionary a = {\n" * n + "}\n" * n + "}\n)\n"


def nested_lists(n: int) -> str:
    return "#usda 1.0\n(\n customLayerData = {\n int[] x = " + "[" * n + "]" * n + "\n}\n)\n"


def nested_prims(n: int) -> str:
    return "#usda 1.0\n" + 'def "a" {\n' * n + "}\n" * n


def nested_tuples(n: int) -> str:
    return '#usda 1.0\ndef Mesh "m" {\n point3f[] points = [' + "(" * n + ")" * n + "]\n}\n"


def patched_points_count(src: Path, dst: Path, count: int = 2 ** 40) -> bool:
    """Copy a .usdc and overwrite the first array-size field that equals the points count with
    ``count`` (a crafted binary file). Returns False when no such field was found."""
    data = bytearray(src.read_bytes())
    needle = (8).to_bytes(8, "little")  # the box's 8 points
    at = data.find(needle, 88)
    if at < 0:
        return False
    data[at:at + 8] = count.to_bytes(8, "little")
    dst.write_bytes(bytes(data))
    return True


def too_many_faces_scene(path: Path, faces: int = 1_000_001) -> Path:
    """A building wall with more faces than ruinkit takes (docs/limits.md): a scan-like mesh."""
    import ruinkit  # noqa: F401
    from pxr import Usd, UsdGeom, Vt

    stage = Usd.Stage.CreateNew(str(path))
    stage.SetMetadata("upAxis", "Z")
    stage.SetMetadata("metersPerUnit", 1.0)
    house = UsdGeom.Xform.Define(stage, "/World/House").GetPrim()
    house.ApplyAPI("RuinRoleAPI")  # one sheet of a wall does not look like a building by itself
    house.GetAttribute("ruin:role").Set("building")
    m = UsdGeom.Mesh.Define(stage, "/World/House/Wall")
    n = int(np.ceil(np.sqrt(faces / 2))) + 1
    x, z = np.meshgrid(np.linspace(0, 10, n), np.linspace(0, 3, n))
    pts = np.stack([x.ravel(), np.zeros(n * n), z.ravel()], axis=1)
    i = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    tris = np.concatenate([np.stack([i, i + 1, i + n], 1), np.stack([i + 1, i + n + 1, i + n], 1)])[:faces]
    m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)))
    m.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(tris), 3, np.int32)))
    m.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(tris.astype(np.int32).ravel()))
    stage.GetRootLayer().Save()
    return path


def assert_finite_layer(layer, name: str = "") -> None:
    """No NaN or inf in any value or time sample of an Sdf layer."""
    import numpy as np
    from pxr import Sdf

    bad = []

    def visit(path):
        if bad or not path.IsPropertyPath():
            return
        attr = layer.GetAttributeAtPath(path)
        if attr is None:
            return
        values = [attr.default] if attr.HasDefaultValue() else []
        values += [layer.QueryTimeSample(path, t) for t in layer.ListTimeSamplesForPath(path)]
        for v in values:
            if isinstance(v, (str, bool, int)) or v is None:
                continue
            try:
                arr = np.asarray(v)
            except Exception:
                continue
            if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
                bad.append(str(path))

    layer.Traverse(Sdf.Path.absoluteRootPath, visit)
    assert not bad, f"non-finite values in {name or layer.identifier}: {bad[:3]}"
