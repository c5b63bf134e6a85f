"""Small stages for the moss and trees tests (helpers only, no tests): a gridded wall with a ledge."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def grid_wall(nx: int, nz: int, size=(4.0, 3.0), y: float = 0.0, origin=(0.0, 0.0)):
    """A vertical wall in the XZ plane facing -Y: (points (n, 3), counts, indices, st (n, 2))."""
    xs = np.linspace(origin[0], origin[0] + size[0], nx + 1)
    zs = np.linspace(origin[1], origin[1] + size[1], nz + 1)
    X, Z = np.meshgrid(xs, zs)
    pts = np.stack([X.ravel(), np.full(X.size, y), Z.ravel()], axis=1)
    st = np.stack([(X.ravel() - xs[0]) / size[0], (Z.ravel() - zs[0]) / size[1]], axis=1)
    idx = []
    for j in range(nz):
        for i in range(nx):
            a = j * (nx + 1) + i
            idx += [a, a + 1, a + nx + 2, a + nx + 1]  # counter-clockwise seen from -Y
    return pts, np.full(nx * nz, 4), np.array(idx), st


def box_faces(lo, hi):
    """A box with its own 4 vertices per face (flat normals): (points (24, 3), counts, indices)."""
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    c = np.array([(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0),
                  (x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)], dtype=float)
    faces = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
    pts = np.concatenate([c[f] for f in faces])
    return pts, np.full(6, 4), np.arange(24)


def write_texture(path: Path, size: int = 64) -> Path:
    import OpenImageIO as oiio

    path.parent.mkdir(parents=True, exist_ok=True)
    yy, xx = np.mgrid[0:size, 0:size]
    img = np.stack([0.7 + 0.2 * ((xx // 8 + yy // 8) % 2), np.full_like(xx, 0.55, dtype=float),
                    np.full_like(xx, 0.45, dtype=float)], axis=-1)
    data = (img * 255).astype(np.uint8)
    buf = oiio.ImageBuf(oiio.ImageSpec(size, size, 3, oiio.UINT8))
    buf.set_pixels(oiio.ROI(0, size, 0, size, 0, 1, 0, 3), data)
    assert buf.write(str(path))
    return path


def write_wall_scene(path: Path, *, up: str = "Z", textured: bool = True, with_uvs: bool = True,
                     with_normals: bool = True, texture_file: str = "tex/brick.png",
                     make_texture: bool = True, ledge: bool = True, st_scale=(1.0, 1.0)) -> Path:
    """A house: a gridded front wall (16 x 12 quads, 4 m x 3 m) with a ledge at 1.5 m, and a
    ground plane. Z up; with ``up="Y"`` the scene is rotated so Y is up."""
    import ruinkit  # noqa: F401
    from pxr import Sdf, Usd, UsdGeom, UsdShade

    path.parent.mkdir(parents=True, exist_ok=True)
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, up)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    world = UsdGeom.Xform.Define(stage, "/World").GetPrim()
    stage.SetDefaultPrim(world)

    def conv(p):
        p = np.asarray(p, dtype=float)
        return np.stack([p[:, 0], p[:, 2], -p[:, 1]], axis=1) if up == "Y" else p

    def mesh(prim_path, pts, counts, idx, st=None):
        m = UsdGeom.Mesh.Define(stage, prim_path)
        m.CreatePointsAttr([tuple(map(float, q)) for q in conv(pts)])
        m.CreateFaceVertexCountsAttr([int(c) for c in counts])
        m.CreateFaceVertexIndicesAttr([int(i) for i in idx])
        m.CreateSubdivisionSchemeAttr("none")
        if with_normals:
            from ruinkit_moss.coverage import fan_triangulate, vertex_normals

            tris, _ = fan_triangulate(np.asarray(counts), np.asarray(idx))
            n = vertex_normals(conv(pts), tris)
            m.CreateNormalsAttr([tuple(map(float, q)) for q in n])
            m.SetNormalsInterpolation("vertex")
        if st is not None and with_uvs:
            st = np.asarray(st) * np.asarray(st_scale)
            pv = UsdGeom.PrimvarsAPI(m).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                      UsdGeom.Tokens.vertex)
            pv.Set([tuple(map(float, q)) for q in st])
        return m

    UsdGeom.Xform.Define(stage, "/World/House")
    pts, counts, idx, st = grid_wall(16, 12)
    wall = mesh("/World/House/Wall_Front", pts, counts, idx, st)
    parts = [wall]
    if ledge:
        lp, lc, li = box_faces((0.5, -0.6, 1.45), (3.5, 0.0, 1.55))
        lst = np.stack([(lp[:, 0]) / 4.0, lp[:, 2] / 3.0], axis=1)
        parts.append(mesh("/World/House/Ledge", lp, lc, li, lst))
    gp = np.array([(-10, -10, 0), (10, -10, 0), (10, 10, 0), (-10, 10, 0)], dtype=float)
    mesh("/World/Ground", gp, [4], [0, 1, 2, 3])
    if textured:
        if make_texture:
            write_texture(path.parent / texture_file)
        mat = UsdShade.Material.Define(stage, "/World/Looks/Brick")
        ps = UsdShade.Shader.Define(stage, "/World/Looks/Brick/PS")
        ps.CreateIdAttr("UsdPreviewSurface")
        tex = UsdShade.Shader.Define(stage, "/World/Looks/Brick/Tex")
        tex.CreateIdAttr("UsdUVTexture")
        tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(texture_file)
        rd = UsdShade.Shader.Define(stage, "/World/Looks/Brick/ST")
        rd.CreateIdAttr("UsdPrimvarReader_float2")
        rd.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
        tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(rd.ConnectableAPI(), "result")
        ps.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(tex.ConnectableAPI(), "rgb")
        mat.CreateSurfaceOutput().ConnectToSource(ps.ConnectableAPI(), "surface")
        for m in parts:
            UsdShade.MaterialBindingAPI.Apply(m.GetPrim()).Bind(mat)
    stage.GetRootLayer().Save()
    return path
