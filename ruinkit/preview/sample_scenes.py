"""Small stages in the processors' conventions, for tests, docs and benchmarks of the preview.

``lit_cube(path)``: a red cube on a grey plane under a DistantLight, with a camera.
``tiny_ruin(path)``: a ground, a textured wall, a fractured wall whose fragments fall
(``xformOp:translate:collapse`` / ``xformOp:orient:collapse`` samples, as a third-party
collapse may write them: ruinkit's own writes one ``xformOp:transform:collapse``; the preview
reads any xform ops, and ``ruin:fragment:breakYear``), a mossy wall (time-sampled ``displayColor`` and
``primvars:ruin:moss``), an ivy BasisCurves with widths and a leaf PointInstancer, written as a
root layer with the ``ruinkit`` timeline record, as ``ruinkit apply`` writes it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

YEARS, SECONDS, FPS = 50.0, 2.0, 24.0  # 48 time codes: year = time code * 50 / 48

CUBE_FACES = np.array([[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]])


def _cube_points(size=1.0, center=(0, 0, 0)) -> np.ndarray:
    h = size / 2
    pts = np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)], float)
    return pts + np.asarray(center, float)


def _box_points(lo, hi) -> np.ndarray:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])], float)


def _mesh(stage, path, points, faces=CUBE_FACES):
    from pxr import UsdGeom, Vt

    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(points, np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray([len(f) for f in faces]))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray([int(i) for f in faces for i in f]))
    mesh.CreateSubdivisionSchemeAttr("none")
    pts = np.asarray(points)
    mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.array([pts.min(0), pts.max(0)], np.float32)))
    return mesh


def _material(stage, path, color, texture: str | None = None):
    from pxr import Sdf, UsdShade

    mat = UsdShade.Material.Define(stage, path)
    shader = UsdShade.Shader.Define(stage, f"{path}/Surface")
    shader.CreateIdAttr("UsdPreviewSurface")
    shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(0.8)
    if texture:
        reader = UsdShade.Shader.Define(stage, f"{path}/StReader")
        reader.CreateIdAttr("UsdPrimvarReader_float2")
        reader.CreateInput("varname", Sdf.ValueTypeNames.Token).Set("st")
        tex = UsdShade.Shader.Define(stage, f"{path}/Texture")
        tex.CreateIdAttr("UsdUVTexture")
        tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(texture)
        tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(reader.ConnectableAPI(), "result")
        tex.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
        shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(tex.ConnectableAPI(), "rgb")
    else:
        shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(tuple(float(c) for c in color))
    mat.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    return mat


def _bind(prim, mat):
    from pxr import UsdShade

    UsdShade.MaterialBindingAPI.Apply(prim).Bind(mat)


def _base_stage(path: Path):
    import ruinkit  # noqa: F401
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    world = UsdGeom.Xform.Define(stage, "/World").GetPrim()
    stage.SetDefaultPrim(world)
    return stage


def _timeline(stage) -> None:
    from ruinkit.layers import set_timing
    from ruinkit.timeline import Timeline

    tl = Timeline(YEARS, SECONDS, FPS)
    layer = stage.GetRootLayer()
    set_timing(layer, tl)
    layer.customLayerData = {"ruinkit": {"timeline": tl.to_metadata()}}


def lit_cube(path: str | Path):
    """A red unit cube resting on a 10 m grey plane, a sun from behind it, a camera at /World/Cam.

    Returns the stage (saved)."""
    from pxr import Gf, UsdGeom, UsdLux

    stage = _base_stage(Path(path))
    _timeline(stage)
    plane = _mesh(stage, "/World/Ground", _box_points((-5, -5, -0.05), (5, 5, 0)))
    cube = _mesh(stage, "/World/Cube", _cube_points(1.0, (0, 0, 0.5)))
    _bind(plane.GetPrim(), _material(stage, "/World/Looks/Grey", (0.5, 0.5, 0.5)))
    _bind(cube.GetPrim(), _material(stage, "/World/Looks/Red", (0.8, 0.05, 0.05)))
    sun = UsdLux.DistantLight.Define(stage, "/World/Sun")
    sun.AddRotateXYZOp().Set(Gf.Vec3f(-30, -20, 0))  # travels along (0.30, -0.5, -0.81): shadow towards the camera
    cam = UsdGeom.Camera.Define(stage, "/World/Cam")
    cam.CreateFocalLengthAttr(35.0)
    cam.CreateHorizontalApertureAttr(36.0)
    cam.CreateVerticalApertureAttr(20.25)
    cam.CreateClippingRangeAttr(Gf.Vec2f(0.1, 100))
    eye, target = Gf.Vec3d(6, -6, 4), Gf.Vec3d(0, 0, 0.5)
    m = Gf.Matrix4d().SetLookAt(eye, target, Gf.Vec3d(0, 0, 1)).GetInverse()
    cam.AddTransformOp().Set(m)
    stage.GetRootLayer().Save()
    return stage


def write_checker_png(path: str | Path, colors=((0.9, 0.7, 0.2), (0.2, 0.3, 0.8)), n: int = 4, size: int = 64) -> None:
    from ruinkit.preview.images import write_image

    ij = (np.arange(size) * n // size)
    check = (ij[:, None] + ij[None, :]) % 2
    img = np.where(check[..., None] == 0, np.asarray(colors[0]), np.asarray(colors[1]))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_image(Path(path), (img * 255).round().astype(np.uint8))


def tiny_ruin(path: str | Path, fragments: int = 4):
    """A little ruin in the processors' conventions (see the module docstring). Returns the stage."""
    from pxr import Gf, Sdf, UsdGeom, UsdLux, Vt

    from ruinkit import tokens

    path = Path(path)
    write_checker_png(path.parent / "textures" / "checker.png")
    stage = _base_stage(path)
    _timeline(stage)
    tc_end = SECONDS * FPS
    tc = lambda year: year * tc_end / YEARS  # noqa: E731
    ground = _mesh(stage, "/World/Ground", _box_points((-6, -6, -0.1), (6, 6, 0)))
    _bind(ground.GetPrim(), _material(stage, "/World/Looks/Ground", (0.35, 0.33, 0.3)))

    # a textured wall with face-varying st
    tex_wall = _mesh(stage, "/World/Building/TexturedWall", _box_points((-3, 1.5, 0), (-1, 1.7, 2)))
    st = np.tile(np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32), (6, 1))
    pv = UsdGeom.PrimvarsAPI(tex_wall.GetPrim()).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                                UsdGeom.Tokens.faceVarying)
    pv.Set(Vt.Vec2fArray.FromNumpy(st))
    _bind(tex_wall.GetPrim(), _material(stage, "/World/Looks/Checker", (1, 1, 1), "./textures/checker.png"))

    # a fractured wall: the source is deactivated, fragments move after their break year
    src = _mesh(stage, "/World/Building/Wall", _box_points((0, 0, 0), (2, 0.2, 2)))
    wall_mat = _material(stage, "/World/Looks/Brick", (0.6, 0.3, 0.2))
    _bind(src.GetPrim(), wall_mat)
    src.GetPrim().SetActive(False)
    UsdGeom.Xform.Define(stage, "/World/Building/Wall_fragments")
    size = 2.0 / fragments
    for i in range(fragments):
        centroid = np.array([size * (i + 0.5), 0.1, 1.0])
        local = _box_points((-size / 2, -0.1, -1.0), (size / 2, 0.1, 1.0))
        frag = _mesh(stage, f"/World/Building/Wall_fragments/frag_{i:04d}", local)
        _bind(frag.GetPrim(), wall_mat)
        prim = frag.GetPrim()
        prim.ApplyAPI(tokens.FRAGMENT_API)
        t_fr = prim.CreateAttribute("xformOp:translate:fracture", Sdf.ValueTypeNames.Double3)
        t_fr.Set(Gf.Vec3d(*centroid))
        ops = ["xformOp:translate:fracture"]
        prim.CreateAttribute(tokens.FRAGMENT_ID, Sdf.ValueTypeNames.Int).Set(i)
        if i % 2 == 1:  # every other fragment falls
            break_year = 10.0 * i
            prim.CreateAttribute(tokens.FRAGMENT_BREAK_YEAR, Sdf.ValueTypeNames.Float).Set(break_year)
            t_co = prim.CreateAttribute("xformOp:translate:collapse", Sdf.ValueTypeNames.Double3)
            o_co = prim.CreateAttribute("xformOp:orient:collapse", Sdf.ValueTypeNames.Quatf)
            for year in (0.0, break_year, break_year + 5, YEARS):
                fall = min(max(year - break_year, 0) / 5, 1)
                t_co.Set(Gf.Vec3d(0, -1.5 * fall, -0.9 * fall), tc(year))
                angle = np.radians(80 * fall)
                o_co.Set(Gf.Quatf(float(np.cos(angle / 2)), float(np.sin(angle / 2)), 0, 0), tc(year))
            ops += ["xformOp:translate:collapse", "xformOp:orient:collapse"]
        UsdGeom.Xformable(prim).GetXformOpOrderAttr().Set(Vt.TokenArray(ops))

    # a mossy wall: displayColor and moss coverage over time
    moss_wall = _mesh(stage, "/World/Building/MossWall", _box_points((2.5, 0, 0), (2.7, 2, 2)))
    _bind(moss_wall.GetPrim(), _material(stage, "/World/Looks/Stone", (0.55, 0.55, 0.52)))
    pvs = UsdGeom.PrimvarsAPI(moss_wall.GetPrim())
    disp = pvs.CreatePrimvar("displayColor", Sdf.ValueTypeNames.Color3fArray, UsdGeom.Tokens.vertex)
    cov = pvs.CreatePrimvar("ruin:moss", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex)
    z = _box_points((2.5, 0, 0), (2.7, 2, 2))[:, 2]
    for year in (0.0, 25.0, 50.0):
        c = np.clip((year / YEARS) * (1.2 - z / 2), 0, 1).astype(np.float32)
        cov.Set(Vt.FloatArray.FromNumpy(c), tc(year))
        col = (1 - c)[:, None] * np.array([0.55, 0.55, 0.52]) + c[:, None] * np.array([0.22, 0.32, 0.12])
        disp.Set(Vt.Vec3fArray.FromNumpy(col.astype(np.float32)), tc(year))

    # ivy: one stem growing up the textured wall, leaves along it
    UsdGeom.Xform.Define(stage, "/World/Ivy")
    stem = UsdGeom.BasisCurves.Define(stage, "/World/Ivy/Stems")
    stem.CreateTypeAttr(UsdGeom.Tokens.linear)
    n = 12
    for year in (0.0, 25.0, 50.0):
        grow = max(year / YEARS, 0.05)
        pts = np.stack([np.full(n, -2.0) + 0.3 * np.sin(np.arange(n)), np.full(n, 1.45),
                        np.linspace(0, 2.0 * grow, n)], axis=1)
        stem.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)), tc(year))
        stem.GetWidthsAttr().Set(Vt.FloatArray.FromNumpy(np.linspace(0.04, 0.01, n).astype(np.float32) * grow), tc(year))
    stem.CreateCurveVertexCountsAttr(Vt.IntArray([n]))
    stem.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
    UsdGeom.PrimvarsAPI(stem.GetPrim()).CreatePrimvar("displayColor", Sdf.ValueTypeNames.Color3fArray,
                                                      UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([Gf.Vec3f(0.3, 0.2, 0.1)]))
    leaves = UsdGeom.PointInstancer.Define(stage, "/World/Ivy/Leaves")
    leaf = _mesh(stage, "/World/Ivy/Leaves/Prototypes/Leaf",
                 np.array([[-0.1, 0, -0.1], [0.1, 0, -0.1], [0.1, 0, 0.1], [-0.1, 0, 0.1]]), faces=[[0, 1, 2, 3]])
    _bind(leaf.GetPrim(), _material(stage, "/World/Looks/Leaf", (0.15, 0.4, 0.1)))
    leaves.CreatePrototypesRel().SetTargets([leaf.GetPath()])
    k = 6
    for year in (0.0, 25.0, 50.0):
        grow = max(year / YEARS, 0.05)
        pos = np.stack([np.full(k, -2.0) + 0.2 * np.cos(np.arange(k)), np.full(k, 1.4),
                        np.linspace(0.2, 2.0 * grow, k)], axis=1)
        leaves.GetPositionsAttr().Set(Vt.Vec3fArray.FromNumpy(pos.astype(np.float32)), tc(year))
        angles = np.linspace(0, np.pi, k) * grow
        quats = [Gf.Quath(float(np.cos(a / 2)), 0, 0, float(np.sin(a / 2))) for a in angles]
        leaves.GetOrientationsAttr().Set(Vt.QuathArray(quats), tc(year))
        leaves.GetScalesAttr().Set(Vt.Vec3fArray.FromNumpy(np.full((k, 3), 0.5 + grow, np.float32)), tc(year))
    leaves.CreateProtoIndicesAttr(Vt.IntArray([0] * k))

    sun = UsdLux.DistantLight.Define(stage, "/World/Sun")
    sun.AddRotateXYZOp().Set(Gf.Vec3f(35, -25, 0))
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(tc_end)
    stage.GetRootLayer().Save()
    return stage
