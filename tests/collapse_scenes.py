"""Small fractured scenes for the collapse tests, written exactly in the fracture contract.

The collapse step reads the fracture layer; these builders write one by hand (boxes, known
adjacency) so the collapse tests do not depend on the fracture algorithm. ``write_scene``
returns the base scene and a ready-made fracture layer; :class:`PrebuiltFracture` is a
processor that copies that layer into its own, standing in for ``fracture`` in
``ruinkit.apply(..., processors=...)``. End-to-end tests with the real fracture live in
``test_collapse_e2e.py``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Vt

import ruinkit
from ruinkit import tokens

_BOX_FACES = np.array([[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]])
_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)


@dataclass
class PartSpec:
    """A building part fractured into axis-aligned boxes (centres, half sizes in part space)."""

    name: str
    centres: np.ndarray
    half: np.ndarray
    role: str = "wall"
    category: str = "auto"
    matrix: np.ndarray = field(default_factory=lambda: np.eye(4))  # part local -> building, row vectors
    authored: dict = field(default_factory=dict)  # extra ruin:destructible:* values on the part
    building: str = ""  # another building of the scene (made beside the main one), else the main one


def wall(name="Wall", nx=6, nz=5, size=0.5, thickness=0.2, origin=(0.0, 0.0, 0.0), up="Z", **kw) -> PartSpec:
    """A wall of nx x nz box fragments standing on up=0, along x."""
    o = np.asarray(origin, float)
    cs, hs = [], []
    for k in range(nz):
        for i in range(nx):
            c = o + np.array([(i + 0.5) * size, 0.0, (k + 0.5) * size])
            h = np.array([size / 2, thickness / 2, size / 2])
            if up == "Y":
                c = c[[0, 2, 1]] * np.array([1, 1, -1])
                h = h[[0, 2, 1]]
            cs.append(c)
            hs.append(h)
    return PartSpec(name, np.array(cs), np.array(hs), **kw)


def _adjacency(world_lo, world_hi, tol=1e-6):
    n = len(world_lo)
    pairs, areas = [], []
    for i in range(n):
        for j in range(i + 1, n):
            ov = np.minimum(world_hi[i], world_hi[j]) - np.maximum(world_lo[i], world_lo[j])
            touching = np.abs(ov) <= tol
            if touching.sum() == 1 and (ov[~touching] > tol).all():
                pairs.append((i, j))
                areas.append(float(np.prod(ov[~touching])))
    return pairs, areas


def write_scene(folder: Path, parts: list[PartSpec], up: str = "Z", building="House", ground=True,
                building_matrix=None, meters_per_unit=1.0, neighbours="auto", anchors=()) -> tuple[Path, Path]:
    """Write ``base.usda`` (intact parts, ground) and ``fracture.usda`` (fragments); return both.

    ``neighbours``: "auto" (touching boxes), or a list of (i, j, area) over all fragments in
    part order. ``anchors``: (name, shape, (lo, hi) or origin) RuinAnchorAPI prims.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    base = Sdf.Layer.CreateNew(str(folder / "base.usda"))
    base.pseudoRoot.SetInfo("upAxis", up)
    base.pseudoRoot.SetInfo("metersPerUnit", meters_per_unit)
    base.defaultPrim = "World"
    frac = Sdf.Layer.CreateAnonymous("fracture.usda")
    bmat = np.eye(4) if building_matrix is None else np.asarray(building_matrix, float)
    world = Sdf.CreatePrimInLayer(base, "/World")
    world.specifier = Sdf.SpecifierDef
    world.typeName = "Xform"
    bpath = f"/World/{building}"
    b = Sdf.CreatePrimInLayer(base, bpath)
    b.specifier = Sdf.SpecifierDef
    b.typeName = "Xform"
    b.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=[tokens.DESTRUCTIBLE_API]))
    _set_xform(b, bmat)
    if ground:
        g = Sdf.CreatePrimInLayer(base, "/World/Ground")
        g.specifier = Sdf.SpecifierDef
        g.typeName = "Mesh"
        q = np.array([[-20, -20, 0], [20, -20, 0], [20, 20, 0], [-20, 20, 0]], float)
        if up == "Y":
            q = q[:, [0, 2, 1]] * np.array([1, 1, -1])
        _mesh_attrs(g, q, np.array([[0, 1, 2, 3]]))
    for name, shape, data in anchors:
        a = Sdf.CreatePrimInLayer(base, f"/World/{name}")
        a.specifier = Sdf.SpecifierDef
        a.typeName = "Cube" if shape == "box" else "Xform"
        a.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=[tokens.ANCHOR_API]))
        attr = Sdf.AttributeSpec(a, "ruin:anchor:shape", Sdf.ValueTypeNames.Token, Sdf.VariabilityUniform)
        attr.default = shape
        if shape == "box":
            lo, hi = np.asarray(data[0], float), np.asarray(data[1], float)
            m = np.eye(4)
            m[[0, 1, 2], [0, 1, 2]] = (hi - lo) / 2
            m[3, :3] = (lo + hi) / 2
            _set_xform(a, m)
            s = Sdf.AttributeSpec(a, "size", Sdf.ValueTypeNames.Double)
            s.default = 2.0
        else:
            m = np.eye(4)
            m[3, :3] = data
            _set_xform(a, m)

    all_lo, all_hi, frag_paths = [], [], []
    for part in parts:
        ppath = f"{bpath}/{part.name}"
        if part.building:
            other = f"/World/{part.building}"
            if base.GetPrimAtPath(other) is None:
                ob = Sdf.CreatePrimInLayer(base, other)
                ob.specifier = Sdf.SpecifierDef
                ob.typeName = "Xform"
                ob.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=[tokens.DESTRUCTIBLE_API]))
            ppath = f"{other}/{part.name}"
        src = Sdf.CreatePrimInLayer(base, ppath)
        src.specifier = Sdf.SpecifierDef
        src.typeName = "Mesh"
        _set_xform(src, part.matrix)
        lo = (part.centres - part.half).min(0)
        hi = (part.centres + part.half).max(0)
        pts = (lo + hi) / 2 + _CORNERS * (hi - lo) / 2
        _mesh_attrs(src, pts, _BOX_FACES)
        schemas = [tokens.ROLE_API]
        role = Sdf.AttributeSpec(src, tokens.ROLE, Sdf.ValueTypeNames.Token, Sdf.VariabilityUniform)
        role.default = part.role
        if part.category != "auto" or part.authored:
            schemas.append(tokens.DESTRUCTIBLE_API)
            cat = Sdf.AttributeSpec(src, "ruin:destructible:category", Sdf.ValueTypeNames.Token, Sdf.VariabilityUniform)
            cat.default = part.category
            for key, value in part.authored.items():
                t = Sdf.ValueTypeNames.Point3f if isinstance(value, (tuple, list)) else Sdf.ValueTypeNames.Float
                a = Sdf.AttributeSpec(src, f"ruin:destructible:{key}", t, Sdf.VariabilityUniform)
                a.default = Gf.Vec3f(*value) if isinstance(value, (tuple, list)) else float(value)
        src.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=schemas))

        over = Sdf.CreatePrimInLayer(frac, ppath)
        over.SetInfo("active", False)
        fx = Sdf.CreatePrimInLayer(frac, f"{ppath}_fragments")
        fx.specifier = Sdf.SpecifierDef
        fx.typeName = "Xform"
        _set_xform(fx, part.matrix)
        to_world = part.matrix @ bmat
        for k, (c, h) in enumerate(zip(part.centres, part.half)):
            fpath = f"{ppath}_fragments/frag_{k:04d}"
            f = Sdf.CreatePrimInLayer(frac, fpath)
            f.specifier = Sdf.SpecifierDef
            f.typeName = "Mesh"
            _mesh_attrs(f, _CORNERS * h, _BOX_FACES)
            t = Sdf.AttributeSpec(f, "xformOp:translate:fracture", Sdf.ValueTypeNames.Double3)
            t.default = Gf.Vec3d(*map(float, c))
            order = Sdf.AttributeSpec(f, "xformOpOrder", Sdf.ValueTypeNames.TokenArray, Sdf.VariabilityUniform)
            order.default = Vt.TokenArray(["xformOp:translate:fracture"])
            f.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=[tokens.FRAGMENT_API]))
            rel = Sdf.RelationshipSpec(f, tokens.FRAGMENT_SOURCE, custom=False)
            rel.targetPathList.explicitItems = [Sdf.Path(ppath)]
            for name, tn, val in ((tokens.FRAGMENT_ID, Sdf.ValueTypeNames.Int, k),
                                  (tokens.FRAGMENT_METHOD, Sdf.ValueTypeNames.Token, "volume"),
                                  (tokens.FRAGMENT_VOLUME, Sdf.ValueTypeNames.Float, float(np.prod(2 * h))),
                                  (tokens.FRAGMENT_ANCHORED, Sdf.ValueTypeNames.Bool, False)):
                a = Sdf.AttributeSpec(f, name, tn, Sdf.VariabilityUniform)
                a.default = val
            corners = (c + _CORNERS * h) @ to_world[:3, :3] + to_world[3, :3]
            all_lo.append(corners.min(0))
            all_hi.append(corners.max(0))
            frag_paths.append(fpath)
    if neighbours == "auto":
        pairs, areas = _adjacency(np.array(all_lo), np.array(all_hi))
        triples = [(i, j, a) for (i, j), a in zip(pairs, areas)]
    else:
        triples = list(neighbours)
    nb: dict[int, list] = {i: [] for i in range(len(frag_paths))}
    for i, j, a in triples:
        nb[i].append((j, a))
        nb[j].append((i, a))
    for i, path in enumerate(frag_paths):
        spec = frac.GetPrimAtPath(path)
        rel = Sdf.RelationshipSpec(spec, tokens.FRAGMENT_NEIGHBORS, custom=False)
        rel.targetPathList.explicitItems = [Sdf.Path(frag_paths[j]) for j, _ in nb[i]]
        a = Sdf.AttributeSpec(spec, tokens.FRAGMENT_CONTACT_AREAS, Sdf.ValueTypeNames.FloatArray, Sdf.VariabilityUniform)
        a.default = Vt.FloatArray([float(x) for _, x in nb[i]])
    base.Save()
    frac.Export(str(folder / "fracture.usda"))
    return folder / "base.usda", folder / "fracture.usda"


def _set_xform(spec, m):
    a = Sdf.AttributeSpec(spec, "xformOp:transform", Sdf.ValueTypeNames.Matrix4d)
    a.default = Gf.Matrix4d(*np.asarray(m, float).ravel().tolist())
    o = Sdf.AttributeSpec(spec, "xformOpOrder", Sdf.ValueTypeNames.TokenArray, Sdf.VariabilityUniform)
    o.default = Vt.TokenArray(["xformOp:transform"])


def _mesh_attrs(spec, points, faces):
    p = Sdf.AttributeSpec(spec, "points", Sdf.ValueTypeNames.Point3fArray)
    p.default = Vt.Vec3fArray.FromNumpy(np.asarray(points, np.float32))
    c = Sdf.AttributeSpec(spec, "faceVertexCounts", Sdf.ValueTypeNames.IntArray)
    c.default = Vt.IntArray.FromNumpy(np.full(len(faces), faces.shape[1], np.int32))
    i = Sdf.AttributeSpec(spec, "faceVertexIndices", Sdf.ValueTypeNames.IntArray)
    i.default = Vt.IntArray.FromNumpy(np.asarray(faces, np.int32).ravel())
    e = Sdf.AttributeSpec(spec, "extent", Sdf.ValueTypeNames.Float3Array)
    pts = np.asarray(points, np.float32)
    e.default = Vt.Vec3fArray.FromNumpy(np.stack([pts.min(0), pts.max(0)]))
    s = Sdf.AttributeSpec(spec, "subdivisionScheme", Sdf.ValueTypeNames.Token, Sdf.VariabilityUniform)
    s.default = "none"


class PrebuiltFracture(ruinkit.Processor):
    """Test stand-in for ``fracture``: copies a fracture layer written by :func:`write_scene`."""

    name = "fracture"
    version = "test"
    params = (ruinkit.Param("layer", str, "", "The prebuilt fracture layer to copy."),)

    def run(self, ctx):
        src = Sdf.Layer.FindOrOpen(ctx.params["layer"])
        for child in src.rootPrims:
            Sdf.CopySpec(src, child.path, ctx.layer, child.path)


def apply_prebuilt(base: Path, frac: Path, out: Path, collapse_settings=None, seed=0, timeline=None):
    """Run the real collapse processor over a prebuilt fracture layer."""
    from ruinkit_collapse import CollapseProcessor

    return ruinkit.apply(base, out, seed=seed, timeline=timeline,
                         processors={"fracture": PrebuiltFracture, "collapse": CollapseProcessor},
                         settings={"fracture": {"layer": str(frac)}, "collapse": collapse_settings or {}})


def fragment_paths(stage):
    from pxr import Usd, UsdGeom

    return [str(p.GetPath()) for p in stage.Traverse() if p.HasAPI(tokens.FRAGMENT_API) and p.IsA(UsdGeom.Mesh)]


def world_points(stage, paths, times):
    """{path: (len(times), k, 3) world vertices} read through the composed transforms."""
    from pxr import Usd, UsdGeom

    out = {p: [] for p in paths}
    pts = {p: np.asarray(UsdGeom.Mesh(stage.GetPrimAtPath(p)).GetPointsAttr().Get(), float) for p in paths}
    for t in times:
        cache = UsdGeom.XformCache(Usd.TimeCode(float(t)))
        for p in paths:
            m = np.array(cache.GetLocalToWorldTransform(stage.GetPrimAtPath(p))).reshape(4, 4)
            out[p].append(pts[p] @ m[:3, :3] + m[3, :3])
    return {p: np.array(v) for p, v in out.items()}


def break_years(stage, paths):
    out = {}
    for p in paths:
        a = stage.GetPrimAtPath(p).GetAttribute(tokens.FRAGMENT_BREAK_YEAR)
        out[p] = float(a.Get()) if a and a.HasAuthoredValue() else -1.0
    return out


def shed_scale(prim, time) -> float:
    """The uniform shrink a fragment's collapse transform carries at ``time`` (1: whole), i.e.
    what its landing shed into a rubble heap: the cube root of the 3x3 determinant."""
    attr = prim.GetAttribute("xformOp:transform:collapse")
    if not attr or not attr.HasAuthoredValue():
        return 1.0
    m = np.array(attr.Get(time))
    return float(np.cbrt(np.linalg.det(m[:3, :3])))
