"""Generate ruinkit's bundled sample town: nine buildings, a ground with streets, trees and props.

Run ``python samples/town/make_town.py [OUTDIR]`` (default: this folder). The output is
deterministic (same bytes every run) and is checked in, so ``make demo`` needs no generation.
Only pxr, numpy and OpenImageIO are used.

Layout of the output::

    town.usda                 /Town (assembly): Looks, Ground, Buildings, Trees, Props, Camera, Sun
    materials.usda            /Looks: UsdPreviewSurface materials reading ./textures/*.png
    buildings/building_XX.usda  one asset per building (component, RuinDestructibleAPI)
    textures/*.png            procedural, tileable textures

Z is up, one unit is one metre. Every mesh has faceVarying ``normals`` and ``primvars:st``
(one UV unit = 2 m, box-projected), ``subdivisionScheme = "none"``, an extent and a material.
Walls, slabs, roofs, frames, panes and door leaves are closed (watertight) solids; each
building also has open, single-sheet details (awning, sign, balcony railing).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pxr import Gf, Kind, Sdf, Usd, UsdGeom, UsdLux, UsdShade, Vt

HERE = Path(__file__).resolve().parent
STOREY = 3.0
WALL_T = 0.3
SLAB_T = 0.25
UV_METRES = 2.0  # one UV unit spans this many metres

# ---------------------------------------------------------------------------------------------
# Mesh building blocks (pure numpy)
# ---------------------------------------------------------------------------------------------


@dataclass
class MeshData:
    """Polygons with shared points; ``closed`` says whether it is a watertight solid."""

    points: list = field(default_factory=list)
    faces: list = field(default_factory=list)  # lists of point indices, counter-clockwise outward
    closed: bool = True
    _index: dict = field(default_factory=dict)

    def vert(self, p) -> int:
        key = tuple(round(float(c), 6) for c in p)
        i = self._index.get(key)
        if i is None:
            i = len(self.points)
            self._index[key] = i
            self.points.append(key)
        return i

    def face(self, pts, outward=None):
        """Add a planar polygon; with ``outward`` its winding is made to agree with it."""
        idx = [self.vert(p) for p in pts]
        if outward is not None:
            n = _newell([self.points[i] for i in idx])
            if float(np.dot(n, outward)) < 0:
                idx = idx[::-1]
        self.faces.append(idx)

    def merge(self, other: "MeshData"):
        for f in other.faces:
            self.faces.append([self.vert(other.points[i]) for i in f])
        self.closed = self.closed and other.closed
        return self

    def tri_count(self) -> int:
        return sum(len(f) - 2 for f in self.faces)


def _newell(p) -> np.ndarray:
    """Unit normal of a planar polygon ``(k, 3)`` (Newell's method; plain floats: k is small)."""
    nx = ny = nz = 0.0
    k = len(p)
    for i in range(k):
        x0, y0, z0 = p[i]
        x1, y1, z1 = p[(i + 1) % k]
        nx += (y0 - y1) * (z0 + z1)
        ny += (z0 - z1) * (x0 + x1)
        nz += (x0 - x1) * (y0 + y1)
    ln = math.sqrt(nx * nx + ny * ny + nz * nz)
    return np.round([nx / ln, ny / ln, nz / ln], 9) + 0.0 if ln > 0 else np.zeros(3)  # no -0, no 1e-16


def slab(origin, u_dir, v_dir, w_dir, width, height, thick, openings=()) -> MeshData:
    """A closed box ``width x height x thick`` with rectangular holes cut through it.

    ``openings`` are ``(u0, v0, u1, v1)`` rectangles in the (u, v) face, which may touch the
    border (a door reaching the bottom). The face is split on the grid of all opening edges,
    so every polygon shares whole edges with its neighbours (no T-junctions): the result is
    watertight and manifold for openings that do not touch each other.
    """
    o, U, V, W = (np.asarray(a, float) for a in (origin, u_dir, v_dir, w_dir))
    us = sorted({0.0, width, *[c for r in openings for c in (r[0], r[2])]})
    vs = sorted({0.0, height, *[c for r in openings for c in (r[1], r[3])]})
    us = [u for u in us if 0.0 <= u <= width]
    vs = [v for v in vs if 0.0 <= v <= height]
    nu, nv = len(us) - 1, len(vs) - 1

    def solid(i, j):
        if not (0 <= i < nu and 0 <= j < nv):
            return False
        cu, cv = (us[i] + us[i + 1]) / 2, (vs[j] + vs[j + 1]) / 2
        return not any(r[0] < cu < r[2] and r[1] < cv < r[3] for r in openings)

    def P(i, j, k):
        return o + U * us[i] + V * vs[j] + W * (thick * k)

    m = MeshData()
    for j in range(nv):
        for i in range(nu):
            if not solid(i, j):
                continue
            m.face([P(i, j, 0), P(i + 1, j, 0), P(i + 1, j + 1, 0), P(i, j + 1, 0)], -W)
            m.face([P(i, j, 1), P(i + 1, j, 1), P(i + 1, j + 1, 1), P(i, j + 1, 1)], W)
            if not solid(i - 1, j):
                m.face([P(i, j, 0), P(i, j + 1, 0), P(i, j + 1, 1), P(i, j, 1)], -U)
            if not solid(i + 1, j):
                m.face([P(i + 1, j, 0), P(i + 1, j + 1, 0), P(i + 1, j + 1, 1), P(i + 1, j, 1)], U)
            if not solid(i, j - 1):
                m.face([P(i, j, 0), P(i + 1, j, 0), P(i + 1, j, 1), P(i, j, 1)], -V)
            if not solid(i, j + 1):
                m.face([P(i, j + 1, 0), P(i + 1, j + 1, 0), P(i + 1, j + 1, 1), P(i, j + 1, 1)], V)
    return m


def box(lo, hi) -> MeshData:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    d = hi - lo
    return slab(lo, (1, 0, 0), (0, 1, 0), (0, 0, 1), d[0], d[1], d[2])


def convex_solid(faces_pts) -> MeshData:
    """A closed convex solid from its polygons; winding comes from the centroid."""
    allp = np.concatenate([np.asarray(f, float) for f in faces_pts])
    c = allp.mean(axis=0)
    m = MeshData()
    for f in faces_pts:
        f = np.asarray(f, float)
        m.face(f, f.mean(axis=0) - c)
    return m


def extrude(poly2d, origin, a_dir, b_dir, c_dir, length) -> MeshData:
    """A convex polygon in the (a, b) plane extruded ``length`` along c (a prism)."""
    o, A, B, C = (np.asarray(x, float) for x in (origin, a_dir, b_dir, c_dir))
    ring0 = [o + A * a + B * b for a, b in poly2d]
    ring1 = [p + C * length for p in ring0]
    n = len(ring0)
    faces = [ring0, ring1]
    faces += [[ring0[i], ring0[(i + 1) % n], ring1[(i + 1) % n], ring1[i]] for i in range(n)]
    return convex_solid(faces)


def cylinder(center_base, radius, height, sides=8, axis="z") -> MeshData:
    poly = [(radius * math.cos(2 * math.pi * k / sides), radius * math.sin(2 * math.pi * k / sides))
            for k in range(sides)]
    c = np.asarray(center_base, float)
    if axis == "z":
        return extrude(poly, c, (1, 0, 0), (0, 1, 0), (0, 0, 1), height)
    if axis == "y":
        return extrude(poly, c, (1, 0, 0), (0, 0, 1), (0, 1, 0), height)
    return extrude(poly, c, (0, 1, 0), (0, 0, 1), (1, 0, 0), height)


def sphere(center, radii, rings=6, segments=10) -> MeshData:
    c, r = np.asarray(center, float), np.asarray(radii, float)

    def P(i, j):  # i: ring 0..rings, j: segment
        th = math.pi * i / rings
        ph = 2 * math.pi * j / segments
        return c + r * np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])

    faces = []
    for j in range(segments):
        faces.append([P(0, 0), P(1, j), P(1, j + 1)])
        faces.append([P(rings, 0), P(rings - 1, j + 1), P(rings - 1, j)])
        for i in range(1, rings - 1):
            faces.append([P(i, j), P(i + 1, j), P(i + 1, j + 1), P(i, j + 1)])
    return convex_solid(faces)


def cone(center_base, radius, height, sides=10) -> MeshData:
    c = np.asarray(center_base, float)
    ring = [c + np.array([radius * math.cos(2 * math.pi * k / sides),
                          radius * math.sin(2 * math.pi * k / sides), 0.0]) for k in range(sides)]
    tip = c + np.array([0.0, 0.0, height])
    faces = [ring] + [[ring[k], ring[(k + 1) % sides], tip] for k in range(sides)]
    return convex_solid(faces)


def sheet(corners_grid, normal) -> MeshData:
    """An open single sheet: a grid of points ``(rows, cols, 3)`` turned into quads."""
    g = np.asarray(corners_grid, float)
    m = MeshData(closed=False)
    for i in range(g.shape[0] - 1):
        for j in range(g.shape[1] - 1):
            m.face([g[i, j], g[i, j + 1], g[i + 1, j + 1], g[i + 1, j]], np.asarray(normal, float))
    return m


def bilinear(p00, p01, p10, p11, rows, cols):
    p00, p01, p10, p11 = (np.asarray(p, float) for p in (p00, p01, p10, p11))
    out = np.zeros((rows + 1, cols + 1, 3))
    for i in range(rows + 1):
        for j in range(cols + 1):
            s, t = i / rows, j / cols
            out[i, j] = (1 - s) * ((1 - t) * p00 + t * p01) + s * ((1 - t) * p10 + t * p11)
    return out


# ---------------------------------------------------------------------------------------------
# Procedural tileable textures
# ---------------------------------------------------------------------------------------------


def _noise(rng, size, scale):
    """Tileable smooth noise in [0, 1]: white noise low-passed in Fourier space."""
    white = rng.standard_normal((size, size))
    f = np.fft.fftfreq(size)
    fx, fy = np.meshgrid(f, f)
    kernel = np.exp(-(fx ** 2 + fy ** 2) * (scale ** 2))
    n = np.real(np.fft.ifft2(np.fft.fft2(white) * kernel))
    n -= n.min()
    return n / max(n.max(), 1e-9)


def _colorize(base, var, *layers):
    img = np.ones(layers[0].shape + (3,)) * np.asarray(base, float)
    for lay, amp in zip(layers, var):
        img = img + (lay[..., None] - 0.5) * np.asarray(amp, float)
    return np.clip(img, 0, 1)


def make_textures(rng) -> dict[str, np.ndarray]:
    S = 256
    y, x = np.mgrid[0:S, 0:S] / S  # one texture = UV_METRES x UV_METRES
    tex = {}
    # brick: 2 m = 30 courses of 6.7 cm? use 24 courses x 8 bricks, running bond
    rows, cols = 24, 8
    r = np.floor(y * rows)
    xu = x * cols + 0.5 * (r % 2)
    bx, by = xu % 1.0, (y * rows) % 1.0
    mortar = (bx < 0.06) | (by < 0.12)
    brick_id = (np.floor(xu) % cols) + r * cols
    tint = np.asarray(rng.random(rows * cols))[brick_id.astype(int) % (rows * cols)]
    n = _noise(rng, S, 90)
    img = _colorize((0.55, 0.24, 0.16), [(0.18, 0.08, 0.05), (0.1, 0.06, 0.05)], tint, n)
    img[mortar] = (0.72, 0.70, 0.64)
    tex["brick"] = img
    n1, n2 = _noise(rng, S, 40), _noise(rng, S, 140)
    tex["plaster"] = _colorize((0.86, 0.84, 0.79), [(0.08,) * 3, (0.1, 0.1, 0.12)], n1, n2)
    n1, n2 = _noise(rng, S, 30), _noise(rng, S, 160)
    tex["concrete"] = _colorize((0.58, 0.58, 0.56), [(0.12,) * 3, (0.1,) * 3], n1, n2)
    # roof tiles: rows of rounded tiles
    rows, cols = 12, 10
    r = np.floor(y * rows)
    tx = (x * cols + 0.5 * (r % 2)) % 1.0
    ty = (y * rows) % 1.0
    shade = 0.55 + 0.45 * np.sqrt(np.clip(1 - (2 * tx - 1) ** 2, 0, 1)) * (0.6 + 0.4 * ty)
    n = _noise(rng, S, 60)
    img = np.stack([0.62 * shade, 0.28 * shade, 0.18 * shade], axis=-1)
    tex["roof_tiles"] = np.clip(img + (n[..., None] - 0.5) * 0.1, 0, 1)
    # wood: planks along u with grain
    n = _noise(rng, S, 25)
    grain = 0.5 + 0.5 * np.sin(2 * np.pi * (y * 40 + 3 * n))
    plank = (y * 8) % 1.0 < 0.04
    img = _colorize((0.45, 0.30, 0.17), [(0.12, 0.08, 0.05)], grain)
    img[plank] *= 0.55
    tex["wood"] = img
    tex["glass"] = _colorize((0.55, 0.68, 0.72), [(0.1, 0.1, 0.1)], _noise(rng, S, 120))
    n1, n2 = _noise(rng, S, 4), _noise(rng, S, 100)
    tex["asphalt"] = _colorize((0.20, 0.20, 0.21), [(0.10,) * 3, (0.06,) * 3], n1, n2)
    # paving: 0.5 m square slabs
    px, py = (x * 4) % 1.0, (y * 4) % 1.0
    joint = (px < 0.03) | (py < 0.03)
    sid = (np.floor(x * 4) + 4 * np.floor(y * 4)).astype(int)
    tint = rng.random(16)[sid]
    img = _colorize((0.62, 0.60, 0.56), [(0.08,) * 3, (0.06,) * 3], tint, _noise(rng, S, 30))
    img[joint] = (0.35, 0.34, 0.32)
    tex["paving"] = img
    n1, n2 = _noise(rng, S, 3), _noise(rng, S, 80)
    tex["grass"] = _colorize((0.30, 0.42, 0.16), [(0.12, 0.14, 0.06), (0.1, 0.08, 0.04)], n1, n2)
    n = _noise(rng, S, 20)
    ridges = 0.5 + 0.5 * np.sin(2 * np.pi * (x * 12 + 2 * n))
    tex["bark"] = _colorize((0.30, 0.22, 0.15), [(0.15, 0.1, 0.07)], ridges)
    n1, n2 = _noise(rng, S, 6), _noise(rng, S, 50)
    tex["leaves"] = _colorize((0.22, 0.40, 0.14), [(0.15, 0.2, 0.08), (0.1, 0.12, 0.05)], n1, n2)
    n1 = _noise(rng, S, 2)
    brushed = np.repeat(_noise(rng, S, 3)[:1], S, axis=0)
    tex["metal"] = _colorize((0.55, 0.56, 0.58), [(0.05,) * 3, (0.12,) * 3], n1, brushed)
    return tex


def write_png(path: Path, img: np.ndarray):
    import OpenImageIO as oiio

    data = np.ascontiguousarray(np.round(np.clip(img, 0, 1) * 255).astype(np.uint8))
    spec = oiio.ImageSpec(data.shape[1], data.shape[0], 3, oiio.UINT8)
    out = oiio.ImageOutput.create(str(path))
    if out is None:
        raise RuntimeError(f"cannot write {path}: {oiio.geterror()}")
    tmp = path.with_suffix(".tmp.png")
    out.open(str(tmp), spec)
    out.write_image(data)
    out.close()
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------
# Materials
# ---------------------------------------------------------------------------------------------

# name: (texture, tint, roughness, metallic, opacity)
MATERIALS = {
    "Brick": ("brick", (1, 1, 1), 0.9, 0.0, 1.0),
    "BrickDark": ("brick", (0.7, 0.75, 0.8), 0.9, 0.0, 1.0),
    "PlasterWhite": ("plaster", (1, 1, 1), 0.85, 0.0, 1.0),
    "PlasterOchre": ("plaster", (1.0, 0.82, 0.55), 0.85, 0.0, 1.0),
    "PlasterRose": ("plaster", (1.0, 0.78, 0.72), 0.85, 0.0, 1.0),
    "PlasterBlue": ("plaster", (0.75, 0.85, 0.95), 0.85, 0.0, 1.0),
    "Concrete": ("concrete", (1, 1, 1), 0.8, 0.0, 1.0),
    "RoofTiles": ("roof_tiles", (1, 1, 1), 0.7, 0.0, 1.0),
    "Wood": ("wood", (1, 1, 1), 0.75, 0.0, 1.0),
    "WoodPainted": ("wood", (0.55, 0.8, 0.7), 0.6, 0.0, 1.0),
    "Glass": ("glass", (1, 1, 1), 0.05, 0.0, 0.25),
    "Asphalt": ("asphalt", (1, 1, 1), 0.95, 0.0, 1.0),
    "Paving": ("paving", (1, 1, 1), 0.85, 0.0, 1.0),
    "Grass": ("grass", (1, 1, 1), 1.0, 0.0, 1.0),
    "Bark": ("bark", (1, 1, 1), 0.95, 0.0, 1.0),
    "Leaves": ("leaves", (1, 1, 1), 0.8, 0.0, 1.0),
    "Metal": ("metal", (1, 1, 1), 0.4, 1.0, 1.0),
    "CarPaint": ("metal", (0.75, 0.18, 0.12), 0.3, 0.6, 1.0),
    "Canvas": ("plaster", (0.7, 0.25, 0.2), 0.9, 0.0, 1.0),
}


def write_materials(path: Path):
    stage = new_stage(path)
    looks = UsdGeom.Scope.Define(stage, "/Looks")
    stage.SetDefaultPrim(looks.GetPrim())
    for name, (tex, tint, rough, metal, opacity) in MATERIALS.items():
        mat = UsdShade.Material.Define(stage, f"/Looks/{name}")
        surf = UsdShade.Shader.Define(stage, f"/Looks/{name}/Surface")
        surf.CreateIdAttr("UsdPreviewSurface")
        reader = UsdShade.Shader.Define(stage, f"/Looks/{name}/StReader")
        reader.CreateIdAttr("UsdPrimvarReader_float2")
        reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
        st_out = reader.CreateOutput("result", Sdf.ValueTypeNames.Float2)
        img = UsdShade.Shader.Define(stage, f"/Looks/{name}/Diffuse")
        img.CreateIdAttr("UsdUVTexture")
        img.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(f"./textures/{tex}.png"))
        img.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(st_out)
        img.CreateInput("wrapS", Sdf.ValueTypeNames.Token).Set("repeat")
        img.CreateInput("wrapT", Sdf.ValueTypeNames.Token).Set("repeat")
        img.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("sRGB")
        if tuple(tint) != (1, 1, 1):
            img.CreateInput("scale", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(*tint, 1.0))
        rgb = img.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
        surf.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(rgb)
        surf.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(rough)
        surf.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(metal)
        if opacity < 1:
            surf.CreateInput("opacity", Sdf.ValueTypeNames.Float).Set(opacity)
            surf.CreateInput("ior", Sdf.ValueTypeNames.Float).Set(1.5)
        mat.CreateSurfaceOutput().ConnectToSource(surf.ConnectableAPI(), "surface")
    stage.GetRootLayer().Save()


# ---------------------------------------------------------------------------------------------
# Writing meshes
# ---------------------------------------------------------------------------------------------


class Writer:
    """Writes MeshData into a stage with normals, st, extent and a material binding."""

    def __init__(self, stage: Usd.Stage, looks: str):
        self.stage = stage
        self.looks = looks
        self.stats = {"meshes": 0, "triangles": 0, "closed": 0, "open": 0}

    def mesh(self, path: str, data: MeshData, material: str) -> UsdGeom.Mesh:
        pts = np.array(data.points, dtype=np.float64)
        counts = np.array([len(f) for f in data.faces], dtype=np.int32)
        idx = np.array([i for f in data.faces for i in f], dtype=np.int32)
        face_n = np.array([_newell([data.points[i] for i in f]) for f in data.faces])
        normals = np.repeat(face_n, counts, axis=0)
        corner = pts[idx]
        # box projection on the dominant axis of each face, mirrored so textures read upright
        axis = np.argmax(np.abs(normals), axis=1)
        sign = np.where(normals[np.arange(len(normals)), axis] >= 0, 1.0, -1.0)
        st = np.empty((len(idx), 2))
        z, x, y = axis == 2, axis == 0, axis == 1
        st[z] = np.stack([corner[z, 0], corner[z, 1] * sign[z]], axis=1)
        st[x] = np.stack([corner[x, 1] * sign[x], corner[x, 2]], axis=1)
        st[y] = np.stack([-corner[y, 0] * sign[y], corner[y, 2]], axis=1)
        st /= UV_METRES
        m = UsdGeom.Mesh.Define(self.stage, path)
        m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)))
        m.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(counts))
        m.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(idx))
        m.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(np.array(normals, dtype=np.float32)))
        m.SetNormalsInterpolation(UsdGeom.Tokens.faceVarying)
        m.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        m.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(
            np.array([pts.min(axis=0), pts.max(axis=0)], dtype=np.float32)))
        if not data.closed:
            m.CreateDoubleSidedAttr(True)
        pv = UsdGeom.PrimvarsAPI(m).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                  UsdGeom.Tokens.faceVarying)
        pv.Set(Vt.Vec2fArray.FromNumpy(np.array(st, dtype=np.float32)))
        self.bind(m.GetPrim(), material)
        self.stats["meshes"] += 1
        self.stats["triangles"] += data.tri_count()
        self.stats["closed" if data.closed else "open"] += 1
        return m

    def bind(self, prim: Usd.Prim, material: str):
        UsdShade.MaterialBindingAPI.Apply(prim)
        mat = UsdShade.Material(self.stage.GetPrimAtPath(f"{self.looks}/{material}"))
        UsdShade.MaterialBindingAPI(prim).Bind(mat)


def xform(stage, path, kind=None, translate=None, rotate_z=None):
    x = UsdGeom.Xform.Define(stage, path)
    if kind:
        Usd.ModelAPI(x.GetPrim()).SetKind(kind)
    if translate is not None:
        x.AddTranslateOp().Set(Gf.Vec3d(*translate))
    if rotate_z is not None:
        x.AddRotateZOp().Set(float(rotate_z))
    return x


def new_stage(path: Path) -> Usd.Stage:
    if path.exists():
        path.unlink()
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    return stage


def reference_looks(stage, root: str, materials_rel: str):
    looks = UsdGeom.Scope.Define(stage, f"{root}/Looks")
    looks.GetPrim().GetReferences().AddReference(materials_rel, "/Looks")
    return f"{root}/Looks"


# ---------------------------------------------------------------------------------------------
# Buildings
# ---------------------------------------------------------------------------------------------


@dataclass
class BuildingSpec:
    name: str
    width: float  # along local x (the front is the -y facade)
    depth: float  # along local y
    floors: int
    wall: str  # material
    roof: str  # "flat" or "gable"
    position: tuple
    rotate_z: float
    awning: str = "Canvas"


BUILDINGS = [
    BuildingSpec("Building_01", 12.0, 12.0, 8, "Concrete", "flat", (14.0, 12.0), 0.0),
    BuildingSpec("Building_02", 10.0, 10.0, 6, "BrickDark", "flat", (-13.0, 11.0), 0.0),
    BuildingSpec("Building_03", 14.0, 9.0, 4, "PlasterOchre", "flat", (14.0, -11.0), 180.0),
    BuildingSpec("Building_04", 9.0, 8.0, 3, "Brick", "gable", (-12.5, -10.5), 180.0),
    BuildingSpec("Building_05", 8.0, 10.0, 3, "PlasterBlue", "flat", (27.5, 11.5), 0.0),
    BuildingSpec("Building_06", 8.0, 7.0, 2, "PlasterRose", "gable", (-26.0, 10.0), 0.0),
    BuildingSpec("Building_07", 7.0, 8.0, 2, "PlasterWhite", "gable", (27.0, -10.5), 180.0),
    BuildingSpec("Building_08", 6.0, 6.0, 1, "Brick", "gable", (-26.0, -9.5), 180.0),
    BuildingSpec("Building_09", 8.0, 6.0, 1, "PlasterWhite", "flat", (9.5, 25.0), -90.0),
]


def _slots(length: float, spacing: float = 2.8) -> list[float]:
    n = max(1, int(round(length / spacing)))
    return [length * (k + 0.5) / n for k in range(n)]


def _window_openings(length, floor, is_front, shop=False):
    """Window (and door) rectangles ``(u0, v0, u1, v1)`` on one facade of one floor."""
    wins, door = [], None
    win_w, win_h, sill = (1.2, 1.5, 0.9)
    slots = _slots(length)
    if floor == 0 and is_front:
        if len(slots) % 2 == 0:
            n = len(slots) + 1 if length / (len(slots) + 1) >= 1.9 else len(slots) - 1
            slots = [length * (k + 0.5) / n for k in range(n)]
        mid = len(slots) // 2
        door = (slots[mid] - 0.6, 0.0, slots[mid] + 0.6, 2.2)
        slots = slots[:mid] + slots[mid + 1:]
        if shop:
            win_w, win_h, sill = (min(2.4, length / (len(slots) + 1) - 0.6), 1.9, 0.5)
    wins = [(c - win_w / 2, sill, c + win_w / 2, sill + win_h) for c in slots]
    return wins, door


def build_asset(spec: BuildingSpec, out_dir: Path, stats: dict, ext: str = ".usdc") -> dict:
    """Write ``buildings/<name><ext>``; returns per-building counts. Crate (``.usdc``) by
    default: the meshes' long arrays parse slowly as text (NVIDIA's UsdAsciiPerformance rule)."""
    path = out_dir / "buildings" / f"{spec.name.lower()}{ext}"
    path.parent.mkdir(parents=True, exist_ok=True)
    stage = new_stage(path)
    root = f"/{spec.name}"
    rp = xform(stage, root, kind=Kind.Tokens.component).GetPrim()
    rp.AddAppliedSchema("RuinDestructibleAPI")  # no schema registration needed
    stage.SetDefaultPrim(rp)
    looks = reference_looks(stage, root, "../materials.usda")
    w = Writer(stage, looks)
    for scope in ("Walls", "Floors", "Roof", "Doors", "Windows", "Details"):
        UsdGeom.Xform.Define(stage, f"{root}/{scope}")
    W, D, T, n = spec.width, spec.depth, WALL_T, spec.floors
    x0, y0 = -W / 2, -D / 2
    shop = spec.name == "Building_09"
    parts = {"wall": 0, "floor": 0, "roof": 0, "door": 0, "window": 0, "glass": 0, "detail": 0}
    # facades: name, origin, u dir, inward dir, length, is_front
    facades = [
        ("Front", (x0, y0, 0), (1, 0, 0), (0, 1, 0), W),
        ("Back", (x0 + W, y0 + D, 0), (-1, 0, 0), (0, -1, 0), W),
        ("Right", (x0 + W, y0 + T, 0), (0, 1, 0), (-1, 0, 0), D - 2 * T),
        ("Left", (x0, y0 + D - T, 0), (0, -1, 0), (1, 0, 0), D - 2 * T),
    ]
    door_no = 0
    for f in range(n):
        z = f * STOREY
        for fname, origin, u, inward, length in facades:
            o = np.array(origin, float) + np.array([0, 0, z])
            wins, door = _window_openings(length, f, fname == "Front", shop)
            if fname in ("Left", "Right") and spec.name in ("Building_02", "Building_06"):
                wins = wins[:1]  # party walls with few windows
            openings = wins + ([door] if door else [])
            U, I = np.array(u, float), np.array(inward, float)
            wall = slab(o, U, (0, 0, 1), I, length, STOREY, T, openings)
            w.mesh(f"{root}/Walls/Wall_F{f}_{fname}", wall, spec.wall)
            parts["wall"] += 1
            fw = 0.07  # frame width
            for k, (u0, v0, u1, v1) in enumerate(wins):
                po = o + U * u0 + np.array([0, 0, v0]) + I * (T / 2 - 0.05)
                frame = slab(po, U, (0, 0, 1), I, u1 - u0, v1 - v0, 0.1,
                             [(fw, fw, u1 - u0 - fw, v1 - v0 - fw)])
                tag = f"F{f}_{fname}_{k:02d}"
                w.mesh(f"{root}/Windows/Window_{tag}", frame, "WoodPainted")
                go = o + U * (u0 + fw) + np.array([0, 0, v0 + fw]) + I * (T / 2 - 0.005)
                glass = slab(go, U, (0, 0, 1), I, u1 - u0 - 2 * fw, v1 - v0 - 2 * fw, 0.01)
                w.mesh(f"{root}/Windows/Glass_{tag}", glass, "Glass")
                parts["window"] += 1
                parts["glass"] += 1
            if door:
                u0, v0, u1, v1 = door
                po = o + U * u0 + I * (T / 2 - 0.06)
                frame = slab(po, U, (0, 0, 1), I, u1 - u0, v1 - v0, 0.12,
                             [(0.08, 0.0, u1 - u0 - 0.08, v1 - v0 - 0.08)])
                w.mesh(f"{root}/Doors/Door_{door_no:02d}_Frame", frame, "Wood")
                lo = o + U * (u0 + 0.08) + I * (T / 2 - 0.025)
                leaf = slab(lo, U, (0, 0, 1), I, u1 - u0 - 0.16, v1 - v0 - 0.08, 0.05)
                w.mesh(f"{root}/Doors/Door_{door_no:02d}", leaf, "Wood")
                parts["door"] += 2
                # open awning over the door: a sloped canvas sheet, two panels deep
                cu = (u0 + u1) / 2
                a0 = o + U * (cu - 1.2) + np.array([0, 0, 2.7])
                a1 = o + U * (cu + 1.2) + np.array([0, 0, 2.7])
                out = -I * 1.2 + np.array([0, 0, -0.45])
                grid = bilinear(a0, a1, a0 + out, a1 + out, 2, 3)
                w.mesh(f"{root}/Details/Awning_{door_no:02d}", sheet(grid, -I + np.array([0, 0, 2])),
                       spec.awning)
                parts["detail"] += 1
                door_no += 1
        # floor slab of this storey (inside the wall ring; touches the walls)
        fl = box((x0 + T, y0 + T, z), (x0 + W - T, y0 + D - T, z + SLAB_T))
        w.mesh(f"{root}/Floors/Floor_F{f}", fl, "Concrete")
        parts["floor"] += 1
    top = n * STOREY
    if spec.roof == "flat":
        w.mesh(f"{root}/Roof/Roof_Slab", box((x0, y0, top), (x0 + W, y0 + D, top + 0.3)), "Concrete")
        # parapet on the front edge
        w.mesh(f"{root}/Roof/Roof_Parapet", box((x0, y0, top + 0.3), (x0 + W, y0 + 0.25, top + 1.0)),
               spec.wall)
        parts["roof"] += 2
    else:
        ov, ridge = 0.35, min(2.2, 0.45 * D)
        prof = [(-D / 2 - ov, 0.0), (D / 2 + ov, 0.0), (0.0, ridge)]
        roof = extrude(prof, (x0 - ov, 0, top), (0, 1, 0), (0, 0, 1), (1, 0, 0), W + 2 * ov)
        w.mesh(f"{root}/Roof/Roof_Gable", roof, "RoofTiles")
        parts["roof"] += 1
        # a chimney standing on the back slope: its bottom face lies in the roof plane (touching)
        half = D / 2 + ov

        def slope(y):
            return top + ridge * (1 - y / half)

        cx0, cx1, cy0, cy1, ct = x0 + W * 0.7, x0 + W * 0.7 + 0.6, D * 0.1, D * 0.1 + 0.6, top + ridge + 0.6
        bot = [(cx0, cy0, slope(cy0)), (cx1, cy0, slope(cy0)), (cx1, cy1, slope(cy1)), (cx0, cy1, slope(cy1))]
        tp = [(x, y, ct) for x, y, _ in bot]
        chim = convex_solid([bot, tp] + [[bot[i], bot[(i + 1) % 4], tp[(i + 1) % 4], tp[i]] for i in range(4)])
        w.mesh(f"{root}/Roof/Chimney", chim, "Brick")
        parts["wall"] += 1
    # a sign over the front (open sheet), and a balcony with an open railing on tall buildings
    sw = min(3.0, W * 0.5)
    # centred above the door; on three-floor buildings the first-floor balcony takes the right
    # half (x >= 0), so the sign moves left of it and never crosses the railing
    sx0, sx1 = (-sw - 0.05, -0.05) if n == 3 else (-sw / 2, sw / 2)
    sg = bilinear((sx0, y0 - 0.05, 3.2), (sx1, y0 - 0.05, 3.2), (sx0, y0 - 0.05, 3.8), (sx1, y0 - 0.05, 3.8),
                  1, 2)
    if n > 1:
        w.mesh(f"{root}/Details/Sign", sheet(sg, (0, -1, 0)), "Metal")
        parts["detail"] += 1
    if n >= 3:
        bf = 2 if n >= 4 else 1
        z = bf * STOREY
        bw = min(4.0, W * 0.4)
        bx = (x0 + W * 0.7 - bw / 2, x0 + W * 0.7 + bw / 2)
        w.mesh(f"{root}/Details/Balcony_F{bf}",
               box((bx[0], y0 - 1.2, z), (bx[1], y0, z + 0.2)), "Concrete")
        h = 1.0
        zr = z + 0.2
        pts = [(bx[0], y0, zr), (bx[0], y0 - 1.15, zr), (bx[1], y0 - 1.15, zr), (bx[1], y0, zr)]
        # the railing wraps three sides: let each panel face outward
        rail = MeshData(closed=False)
        for a, b, nrm in ((pts[0], pts[1], (-1, 0, 0)), (pts[1], pts[2], (0, -1, 0)),
                          (pts[2], pts[3], (1, 0, 0))):
            rail.face([a, b, (b[0], b[1], zr + h), (a[0], a[1], zr + h)], np.array(nrm, float))
        w.mesh(f"{root}/Details/Railing_F{bf}", rail, "Metal")
        parts["detail"] += 2
    stage.GetRootLayer().Save()
    for k, v in w.stats.items():
        stats[k] = stats.get(k, 0) + v
    return {"name": spec.name, "floors": n, **parts, **w.stats}


# ---------------------------------------------------------------------------------------------
# Town
# ---------------------------------------------------------------------------------------------

# street layout: an east-west street (y in [-3, 3]) and a north-south street (x in [-3, 3]),
# each with 2 m pavements; grass elsewhere. The ground spans [-35, 35]^2.
GROUND_HALF = 35.0
SITE_LAYER = "site.usdc"  # town.usda's sublayer holding the ground, trees and props

# /Town/Buildings is a group (a Scope: not Xformable), so the model hierarchy runs unbroken from
# the /Town assembly to each building component (USD's and NVIDIA's KindChecker). Discovery
# takes the children for buildings by their RuinDestructibleAPI, not the group by its name.
BUILDINGS_SCOPE_KIND = Kind.Tokens.group
STREET_HALF, WALK = 3.0, 2.0


def ground_mesh() -> tuple[MeshData, list[int], list[int]]:
    lines = sorted({*np.arange(-GROUND_HALF, GROUND_HALF + 0.01, 5.0),
                    -STREET_HALF - WALK, -STREET_HALF, STREET_HALF, STREET_HALF + WALK})
    lines = [float(v) for v in lines]
    m = MeshData(closed=False)
    asphalt, paving = [], []
    for j in range(len(lines) - 1):
        for i in range(len(lines) - 1):
            xa, xb, ya, yb = lines[i], lines[i + 1], lines[j], lines[j + 1]
            cx, cy = (xa + xb) / 2, (ya + yb) / 2
            fi = len(m.faces)
            m.face([(xa, ya, 0), (xb, ya, 0), (xb, yb, 0), (xa, yb, 0)], np.array([0, 0, 1.0]))
            if abs(cx) < STREET_HALF or abs(cy) < STREET_HALF:
                asphalt.append(fi)
            elif abs(cx) < STREET_HALF + WALK or abs(cy) < STREET_HALF + WALK:
                paving.append(fi)
    return m, asphalt, paving


TREES = [  # name, species, x, y, height
    ("Tree_01", "oak", -6.5, 20.0, 7.0),
    ("Tree_02", "birch", 6.5, -20.0, 8.0),
    ("Tree_03", "pine", -20.0, -22.0, 9.0),
    ("Tree_04", "oak", 22.0, 24.0, 6.5),
    ("Tree_05", "birch", -19.0, 24.0, 7.5),
    ("Tree_06", "pine", 21.0, -24.0, 8.5),
]


def tree_meshes(species, height):
    trunk_h = height * (0.45 if species != "pine" else 0.3)
    r = 0.18 if species != "birch" else 0.13
    trunk = cylinder((0, 0, 0), r, trunk_h + 0.5, sides=8)
    if species == "pine":
        canopy = cone((0, 0, trunk_h), height * 0.22, height - trunk_h, sides=10)
    else:
        cr = (height - trunk_h) / 2
        canopy = sphere((0, 0, trunk_h + cr * 0.9), (cr * 1.1, cr * 1.1, cr), rings=6, segments=10)
    return trunk, canopy


def bench_meshes():
    seat = box((-0.9, -0.22, 0.42), (0.9, 0.22, 0.48))
    back = box((-0.9, 0.17, 0.55), (0.9, 0.22, 0.9))
    legs = MeshData()
    for x in (-0.8, 0.75):
        legs.merge(box((x, -0.2, 0.0), (x + 0.05, 0.2, 0.42)))
        legs.merge(box((x, 0.17, 0.48), (x + 0.05, 0.22, 0.55)))  # back support, on the seat
    return {"Seat": (seat, "Wood"), "Back": (back, "Wood"), "Legs": (legs, "Metal")}


def lamp_meshes():
    pole = cylinder((0, 0, 0), 0.07, 4.2, sides=8)
    arm = box((-0.04, -0.04, 4.1), (0.6, 0.04, 4.18))
    head = box((0.45, -0.12, 3.92), (0.75, 0.12, 4.1))
    lamp_glass = box((0.48, -0.09, 3.86), (0.72, 0.09, 3.92))
    return {"Pole": (pole.merge(arm), "Metal"), "Head": (head, "Metal"), "LampGlass": (lamp_glass, "Glass")}


def car_meshes():
    L, Wd = 4.2, 1.7
    body_prof = [(-L / 2, 0.3), (L / 2, 0.3), (L / 2, 0.75), (L / 2 - 0.3, 0.95), (-L / 2 + 0.2, 0.95),
                 (-L / 2, 0.8)]
    body = extrude(body_prof, (0, -Wd / 2, 0), (1, 0, 0), (0, 0, 1), (0, 1, 0), Wd)
    cabin_prof = [(-1.2, 0.95), (0.9, 0.95), (0.35, 1.45), (-1.0, 1.45)]
    cabin = extrude(cabin_prof, (0, -Wd / 2 + 0.1, 0), (1, 0, 0), (0, 0, 1), (0, 1, 0), Wd - 0.2)
    wheels = MeshData()
    for x in (-1.35, 1.3):
        for y in (-Wd / 2 - 0.22, Wd / 2):  # outside the body, touching its sides
            wheels.merge(cylinder((x, y, 0.32), 0.32, 0.22, sides=12, axis="y"))
    return {"Body": (body, "CarPaint"), "Cabin": (cabin, "Glass"), "Wheels": (wheels, "Metal")}


PROPS = [  # name, kind, x, y, rotate_z
    ("Bench_01", "bench", -8.0, 4.2, 0.0),
    ("Bench_02", "bench", 10.0, -4.2, 180.0),
    ("Bench_03", "bench", 4.2, -18.0, -90.0),
    ("LampPost_01", "lamp", -4.5, 4.5, 180.0),
    ("LampPost_02", "lamp", 4.5, -4.5, 0.0),
    ("LampPost_03", "lamp", 20.0, 4.5, 180.0),
    ("LampPost_04", "lamp", -20.0, -4.5, 0.0),
    ("Car_01", "car", 12.0, 1.4, 8.0),
]


def add_camera_and_sun(stage, root: str, eye, target, far: float) -> None:
    """``root/Camera`` looking from ``eye`` at ``target`` (a 24 mm lens, 16:9) and ``root/Sun``,
    a warm distant light from the south-east at 45 degrees."""
    cam = UsdGeom.Camera.Define(stage, f"{root}/Camera")
    cam.AddTransformOp().Set(_look_at(eye, target))
    cam.CreateFocalLengthAttr(24.0)
    cam.CreateHorizontalApertureAttr(36.0)
    cam.CreateVerticalApertureAttr(20.25)
    cam.CreateClippingRangeAttr(Gf.Vec2f(0.5, far))
    sun = UsdLux.DistantLight.Define(stage, f"{root}/Sun")
    sun.AddRotateXYZOp().Set(Gf.Vec3f(45.0, 0.0, 35.0))
    sun.CreateIntensityAttr(3.0)
    sun.CreateAngleAttr(0.53)
    sun.CreateColorAttr(Gf.Vec3f(1.0, 0.95, 0.86))


def _look_at(eye, target, up=(0, 0, 1)) -> Gf.Matrix4d:
    eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
    z = eye - target
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return Gf.Matrix4d(*x, 0, *y, 0, *z, 0, *eye, 1)


def build_town(out_dir: Path) -> dict:
    """Write every file of the sample into ``out_dir``; returns counts for the report."""
    out_dir = Path(out_dir)
    (out_dir / "buildings").mkdir(parents=True, exist_ok=True)
    (out_dir / "textures").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(20261214)
    for name, img in make_textures(rng).items():
        write_png(out_dir / "textures" / f"{name}.png", img)
    write_materials(out_dir / "materials.usda")

    stats: dict = {}
    per_building = [build_asset(spec, out_dir, stats) for spec in BUILDINGS]

    stage = new_stage(out_dir / "town.usda")
    town = xform(stage, "/Town", kind=Kind.Tokens.assembly)
    stage.SetDefaultPrim(town.GetPrim())
    looks = reference_looks(stage, "/Town", "./materials.usda")
    w = Writer(stage, looks)
    # the site's meshes (ground, trees, props: long arrays) go into a crate sublayer, so the
    # town.usda a user opens stays short, readable text (NVIDIA's UsdAsciiPerformance rule)
    site_path = out_dir / SITE_LAYER
    site_path.unlink(missing_ok=True)
    site = Sdf.Layer.CreateNew(str(site_path))
    stage.GetRootLayer().subLayerPaths = [f"./{SITE_LAYER}"]
    stage.SetEditTarget(Usd.EditTarget(site))

    g, asphalt, paving = ground_mesh()
    gm = w.mesh("/Town/Ground", g, "Grass")
    for name, faces, mat in (("Streets", asphalt, "Asphalt"), ("Pavements", paving, "Paving")):
        sub = UsdGeom.Subset.CreateGeomSubset(gm, name, UsdGeom.Tokens.face, Vt.IntArray(faces),
                                              UsdShade.Tokens.materialBind, UsdGeom.Tokens.nonOverlapping)
        w.bind(sub.GetPrim(), mat)
    UsdGeom.Subset.SetFamilyType(gm, UsdShade.Tokens.materialBind, UsdGeom.Tokens.nonOverlapping)

    stage.SetEditTarget(Usd.EditTarget(stage.GetRootLayer()))  # the buildings: references, in town.usda
    grp = UsdGeom.Scope.Define(stage, "/Town/Buildings")
    if BUILDINGS_SCOPE_KIND:
        Usd.ModelAPI(grp.GetPrim()).SetKind(BUILDINGS_SCOPE_KIND)
    for spec in BUILDINGS:
        b = xform(stage, f"/Town/Buildings/{spec.name}", translate=(*spec.position, 0.0),
                  rotate_z=spec.rotate_z)
        b.GetPrim().GetReferences().AddReference(f"./buildings/{spec.name.lower()}.usdc")

    stage.SetEditTarget(Usd.EditTarget(site))
    grp = UsdGeom.Scope.Define(stage, "/Town/Trees")
    Usd.ModelAPI(grp.GetPrim()).SetKind(Kind.Tokens.group)
    for name, species, x, y, h in TREES:
        t = xform(stage, f"/Town/Trees/{name}", kind=Kind.Tokens.component, translate=(x, y, 0.0))
        t.GetPrim().AddAppliedSchema("RuinGrowthAPI")
        t.GetPrim().CreateAttribute("ruin:growth:species", Sdf.ValueTypeNames.Token, custom=False,
                                    variability=Sdf.VariabilityUniform).Set(species)
        trunk, canopy = tree_meshes(species, h)
        w.mesh(f"/Town/Trees/{name}/Trunk", trunk, "Bark")
        w.mesh(f"/Town/Trees/{name}/Canopy", canopy, "Leaves")

    grp = UsdGeom.Scope.Define(stage, "/Town/Props")
    Usd.ModelAPI(grp.GetPrim()).SetKind(Kind.Tokens.group)
    makers = {"bench": bench_meshes, "lamp": lamp_meshes, "car": car_meshes}
    for name, kind, x, y, rz in PROPS:
        xform(stage, f"/Town/Props/{name}", kind=Kind.Tokens.component, translate=(x, y, 0.0), rotate_z=rz)
        for part, (data, mat) in makers[kind]().items():
            w.mesh(f"/Town/Props/{name}/{part}", data, mat)

    stage.SetEditTarget(Usd.EditTarget(stage.GetRootLayer()))
    add_camera_and_sun(stage, "/Town", (52.0, -58.0, 38.0), (2.0, 0.0, 4.0), 1000.0)
    town.GetPrim().SetChildrenReorder(["Looks", "Ground", "Buildings", "Trees", "Props", "Camera", "Sun"])
    stage.GetRootLayer().Save()
    site.Save()

    for k, v in w.stats.items():
        stats[k] = stats.get(k, 0) + v
    return {"total": stats, "buildings": per_building}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out_dir", nargs="?", default=str(HERE), help="output folder (default: beside this script)")
    ap.add_argument("-q", "--quiet", action="store_true")
    args = ap.parse_args(argv)
    report = build_town(Path(args.out_dir))
    if not args.quiet:
        t = report["total"]
        print(f"meshes {t['meshes']} (closed {t['closed']}, open {t['open']}), triangles {t['triangles']}")
        for b in report["buildings"]:
            print(f"  {b['name']}: {b['floors']} floor(s), {b['meshes']} meshes, {b['triangles']} triangles")
    return 0


if __name__ == "__main__":
    sys.exit(main())
