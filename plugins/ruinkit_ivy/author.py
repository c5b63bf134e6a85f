"""Writing the plants: Sdf-level specs in one change block, arrays through Vt.FromNumpy.

Per plant ``<Building>/RuinIvy/<Plant>`` for a plant rooted on a building (an automatic root,
or a user root below the building's prim), else ``/<defaultPrim>/Ivy/<Plant>`` (Xform with
RuinIvyAPI and the values it grew with):

* ``Stems``: a linear ``BasisCurves``, one curve per branch, constant ``curveVertexCounts``;
  ``points`` and ``widths`` (vertex) are time-sampled every ``sampleYears``: the points not
  yet grown sit at the growing tip (interpolated between nodes), their widths are 0, a
  stem thickens with age and thins to 0 when it withers; static ``primvars:growth``
  (stem length from the root over the plant's longest, 0 to 1).
* ``Leaves``: a ``PointInstancer`` of three leaf meshes (children ``Prototypes/Leaf_0..2``),
  constant positions, orientations and protoIndices, time-sampled ``scales`` from 0. A plant
  without leaves gets no instancer (never an empty array).

Materials ``IvyStem``, ``IvyLeaf`` and ``IvyLeafDry`` (UsdPreviewSurface) under the same home:
``<Building>/RuinMaterials`` or ``/<defaultPrim>/RuinMaterials``, so a building referenced on
its own keeps its ivy's look (no relationship leaves the building).
Runs of identical samples keep only their ends (USD holds and interpolates the same).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pxr import Gf, Sdf, Vt

from ruinkit.arrays import float_array, int_array, vec3f_array
from ruinkit_ivy.growth import GrowthResult
from ruinkit_ivy.leaves import (LEAF_GROW_YEARS, PROTOTYPES, Leaves, leaf_dead, leaf_outline, leaf_scale,
                                stem_factor, wither)

STEM_COLOR = (0.30, 0.22, 0.13)
DEAD_STEM_COLOR = (0.46, 0.39, 0.31)
LEAF_COLOR = (0.13, 0.30, 0.08)
DEAD_LEAF_COLOR = (0.45, 0.33, 0.16)
MATURE_YEARS = 8.0


@dataclass
class PlantOut:
    """What the writer needs of one plant."""

    name: str
    index: int  # plant index in the growth
    attrs: dict  # ruin:ivy:* name -> (Sdf type, value)
    stem_width: float  # stage units
    wither_years: float
    home: str | None = None  # the building prim it belongs to; None: the site (the default prim)


def _spec(layer, path: str, type_name: str = "", specifier=Sdf.SpecifierDef) -> Sdf.PrimSpec:
    spec = Sdf.CreatePrimInLayer(layer, path)
    spec.specifier = specifier
    if type_name:
        spec.typeName = type_name
    return spec


def _attr(spec, name, type_name, value=None, uniform=False, interpolation=None):
    a = Sdf.AttributeSpec(spec, name, type_name,
                          Sdf.VariabilityUniform if uniform else Sdf.VariabilityVarying)
    if value is not None:
        a.default = value
    if interpolation:
        a.SetInfo("interpolation", interpolation)
    return a


def _rel(spec, name, targets):
    r = Sdf.RelationshipSpec(spec, name)
    r.targetPathList.explicitItems = [Sdf.Path(t) for t in targets]  # in order (prototypes index them)
    return r


def _apply_api(spec, *names):
    items = list(spec.GetInfo("apiSchemas").prependedItems) if spec.HasInfo("apiSchemas") else []
    spec.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=items + [n for n in names if n not in items]))


def _material(layer, path: str, color) -> None:
    mat = _spec(layer, path, "Material")
    shader = _spec(layer, path + "/Surface", "Shader")
    _attr(shader, "info:id", Sdf.ValueTypeNames.Token, "UsdPreviewSurface", uniform=True)
    _attr(shader, "inputs:diffuseColor", Sdf.ValueTypeNames.Color3f, Gf.Vec3f(*color))
    _attr(shader, "inputs:roughness", Sdf.ValueTypeNames.Float, 0.8)
    _attr(shader, "outputs:surface", Sdf.ValueTypeNames.Token)
    out = _attr(mat, "outputs:surface", Sdf.ValueTypeNames.Token)
    out.connectionPathList.Prepend(Sdf.Path(path + "/Surface.outputs:surface"))


def _settled(births: np.ndarray, dooms: np.ndarray, grow_years: float, wither_years: float) -> float:
    """Year after which nothing of these nodes changes any more."""
    end = float(births.max()) + grow_years if len(births) else 0.0
    fallen = dooms[np.isfinite(dooms)]
    if len(fallen):
        end = max(end, float(fallen.max()) + wither_years)
    return end


def _years_until(years, timecodes, settled: float):
    """The sample (year, timecode) pairs up to the first one at or after ``settled``."""
    out = []
    for y, tc in zip(years, timecodes):
        out.append((y, tc))
        if y >= settled:
            break
    return out


class _Samples:
    """Writes an attribute's time samples as they come, dropping repeats: a run of equal
    values keeps its first and last sample (its last only when a change follows), so USD's
    held and interpolated values are unchanged. Keeps one sample in memory."""

    def __init__(self, layer, path, convert):
        self.layer, self.path, self.convert = layer, path, convert
        self.prev = None  # (timecode, bytes, array, written)
        self.count = 0
        self.times: list[float] = []

    def add(self, tc, value: np.ndarray) -> None:
        key = value.tobytes()
        if self.prev is None or key != self.prev[1]:
            if self.prev is not None and not self.prev[3]:
                self._write(self.prev[0], self.prev[2])
            self._write(tc, value)
            self.prev = (tc, key, value, True)
        else:
            self.prev = (tc, key, value, False)

    def _write(self, tc, value) -> None:
        self.layer.SetTimeSample(self.path, tc, self.convert(value))
        self.count += 1
        self.times.append(tc)


def curve_layout(g: GrowthResult, plant: int):
    """Node indices of a plant's curves, in order, and their vertex counts (branches of
    at least two nodes). Returns (nodes (n,), counts (c,))."""
    sel = np.nonzero(g.plant == plant)[0]
    if not len(sel):
        return sel, np.zeros(0, np.int64)
    br = g.branch[sel]
    starts = np.concatenate([[0], np.nonzero(np.diff(br))[0] + 1])
    counts = np.diff(np.concatenate([starts, [len(sel)]]))
    keep = np.repeat(counts >= 2, counts)
    sel = sel[keep]
    counts = counts[counts >= 2]
    return sel, counts


def stems_at(g: GrowthResult, nodes: np.ndarray, counts: np.ndarray, years,
             stem_width: float, wither_years: float):
    """Points (s, n, 3) and widths (s, n) of a plant's curves at each of ``years`` (s,)."""
    years = np.asarray(years, float).reshape(-1, 1)
    birth = g.birth[nodes]
    pos = g.pos[nodes]
    born = birth[None, :] <= years  # (s, n)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    curve = np.repeat(np.arange(len(counts)), counts)
    n_born = np.add.reduceat(born.astype(np.int64), starts, axis=1)  # (s, c)
    last = starts[None, :] + np.maximum(n_born - 1, 0)
    nxt = np.minimum(last + 1, (starts + counts - 1)[None, :])
    span = birth[nxt] - birth[last]
    ok = (n_born > 0) & (nxt > last) & (span > 0)
    frac = np.where(ok, np.clip((years - birth[last]) / np.where(span > 0, span, 1.0), 0.0, 1.0), 0.0)
    tip = pos[last] + (pos[nxt] - pos[last]) * frac[..., None]  # (s, c, 3)
    points = np.where(born[..., None], pos[None], tip[:, curve])
    age = np.where(born, years - birth[None, :], 0.0)
    widths = stem_width * np.sqrt(np.clip(age / MATURE_YEARS, 0.0, 1.0))
    widths *= stem_factor(g.doom[nodes], None if g.fell is None else g.fell[nodes], years, wither_years)
    return points, widths


def stem_colors(g: GrowthResult, nodes: np.ndarray, years, wither_years: float) -> np.ndarray:
    """Colours (s, n, 3) of a plant's stem nodes: woody brown while alive, dry grey-brown
    as a cut-off stem dies back (they change only where something dies back, so a healthy
    plant's colours are written once)."""
    years = np.asarray(years, float).reshape(-1, 1)
    w = wither(g.doom[nodes][None, :], years, wither_years)[..., None]
    live = np.asarray(STEM_COLOR)
    return (np.asarray(DEAD_STEM_COLOR) + (live - np.asarray(DEAD_STEM_COLOR)) * w).astype(np.float32)


def write(layer: Sdf.Layer, root: str, to_home: dict, plants: list[PlantOut],
          g: GrowthResult, leaves: Leaves, years: list[float], timecodes: list[float]) -> dict:
    """Author every plant into ``layer``, each under its home (``plant.home``, else ``root``).

    to_home : home prim path -> (4, 4) matrix cancelling its world transform (the plants are
        grown in world space), or None where it has none.
    Returns counts for the report."""
    stats = {"plants": 0, "curves": 0, "points": 0, "leaves": 0, "samples": 0}
    leaf_plant = g.plant[leaves.node] if len(leaves.node) else np.zeros(0, np.int64)
    homes: dict[str, list] = {}
    for plant in plants:
        nodes, counts = curve_layout(g, plant.index)
        if len(counts):
            homes.setdefault(plant.home or root, []).append((plant, nodes, counts))
    with Sdf.ChangeBlock():
        for home, members in homes.items():
            _write_home(layer, home, "Ivy" if home == root else "RuinIvy", to_home.get(home), members, g, leaves,
                        leaf_plant, years, timecodes, stats)
    return stats


def _write_home(layer, home, holder, xform, members, g, leaves, leaf_plant, years, timecodes, stats) -> None:
    """The plants of one home (a building, or the site): its ivy materials, the holder Xform
    that cancels the home's transform, and each plant below it."""
    mats = f"{home}/RuinMaterials"
    ivy = f"{home}/{holder}"
    _spec(layer, mats, "Scope")
    _material(layer, f"{mats}/IvyStem", STEM_COLOR)
    _material(layer, f"{mats}/IvyLeaf", LEAF_COLOR)
    _material(layer, f"{mats}/IvyLeafDry", DEAD_LEAF_COLOR)
    ivy_spec = _spec(layer, ivy, "Xform")
    if xform is not None:
        _attr(ivy_spec, "xformOp:transform", Sdf.ValueTypeNames.Matrix4d, Gf.Matrix4d(xform.tolist()))
        _attr(ivy_spec, "xformOpOrder", Sdf.ValueTypeNames.TokenArray,
              Vt.TokenArray(["xformOp:transform"]), uniform=True)
    for plant, nodes, counts in members:
        ppath = f"{ivy}/{plant.name}"
        pspec = _spec(layer, ppath, "Xform")
        _apply_api(pspec, "RuinIvyAPI")
        for name, (tname, value) in plant.attrs.items():
            _attr(pspec, name, tname, value, uniform=True)
        stats["plants"] += 1
        _write_stems(layer, f"{ppath}/Stems", g, nodes, counts, plant, years, timecodes, mats, stats)
        sel = np.nonzero(leaf_plant == plant.index)[0]
        if len(sel):
            _write_leaves(layer, f"{ppath}/Leaves", g, leaves, sel, plant, years, timecodes, mats, stats)


def _write_stems(layer, path, g, nodes, counts, plant, years, timecodes, mats, stats):
    spec = _spec(layer, path, "BasisCurves")
    _apply_api(spec, "MaterialBindingAPI")
    _attr(spec, "type", Sdf.ValueTypeNames.Token, "linear", uniform=True)
    _attr(spec, "wrap", Sdf.ValueTypeNames.Token, "nonperiodic", uniform=True)
    _attr(spec, "curveVertexCounts", Sdf.ValueTypeNames.IntArray, int_array(counts))
    path_len = g.path[nodes]
    growth = path_len / path_len.max() if path_len.max() > 0 else np.zeros(len(nodes))
    _attr(spec, "primvars:growth", Sdf.ValueTypeNames.FloatArray, float_array(growth), interpolation="vertex")
    doom = g.doom[nodes]
    _attr(spec, "primvars:ruin:ivy:diebackYear", Sdf.ValueTypeNames.FloatArray,
          float_array(np.where(np.isfinite(doom), doom, -1.0)), interpolation="vertex")
    pos = g.pos[nodes]
    pad = plant.stem_width * 0.5
    lo, hi = pos.min(axis=0) - pad, pos.max(axis=0) + pad
    ext_attr = _attr(spec, "extent", Sdf.ValueTypeNames.Float3Array, vec3f_array(np.stack([lo, hi])))
    _rel(spec, "material:binding", [f"{mats}/IvyStem"])
    pts_attr = _attr(spec, "points", Sdf.ValueTypeNames.Point3fArray)
    w_attr = _attr(spec, "widths", Sdf.ValueTypeNames.FloatArray, interpolation="vertex")
    c_attr = _attr(spec, "primvars:displayColor", Sdf.ValueTypeNames.Color3fArray, interpolation="vertex")
    p_samples = _Samples(layer, pts_attr.path, vec3f_array)
    w_samples = _Samples(layer, w_attr.path, float_array)
    c_samples = _Samples(layer, c_attr.path, vec3f_array)
    settled = _settled(g.birth[nodes], g.doom[nodes], MATURE_YEARS, plant.wither_years)
    use = _years_until(years, timecodes, settled)
    dies_back = bool(np.isfinite(g.doom[nodes]).any())
    if not dies_back:  # one colour for good
        c_attr.default = vec3f_array(np.tile(np.asarray(STEM_COLOR, np.float32), (len(nodes), 1)))
    extents = {}  # timecode -> (2, 3): the extent rule wants it right at every sample
    chunk = max(1, int(2_000_000 // max(len(nodes), 1)))  # bound the (samples, points, 3) arrays
    for lo_i in range(0, len(use), chunk):
        part = use[lo_i: lo_i + chunk]
        part_years = [y for y, _ in part]
        all_pts, all_w = stems_at(g, nodes, counts, part_years, plant.stem_width, plant.wither_years)
        all_c = stem_colors(g, nodes, part_years, plant.wither_years)
        all_pts = all_pts.astype(np.float32)
        all_w = all_w.astype(np.float32)
        half = all_w.max(axis=1, keepdims=True) * np.float32(0.5)  # every sample's bounds at once
        lows, highs = all_pts.min(axis=1) - half, all_pts.max(axis=1) + half
        for i, (year, tc) in enumerate(part):
            p_samples.add(tc, all_pts[i])
            w_samples.add(tc, all_w[i])
            if dies_back:
                c_samples.add(tc, all_c[i])
            extents[tc] = np.stack([lows[i], highs[i]])
    ext_times = sorted(set(p_samples.times) | set(w_samples.times))
    for tc in ext_times:
        layer.SetTimeSample(ext_attr.path, tc, vec3f_array(extents[tc]))
    if ext_times:  # read at the default time (a single sample is not time-varying): the last state
        ext_attr.default = vec3f_array(extents[ext_times[-1]])
    stats["samples"] += p_samples.count
    stats["curves"] += len(counts)
    stats["points"] += len(nodes)


def _write_leaves(layer, path, g, leaves, sel, plant, years, timecodes, mats, stats):
    spec = _spec(layer, path, "PointInstancer")
    protos = []
    _spec(layer, f"{path}/Prototypes", "Scope")
    for v in range(2 * PROTOTYPES):  # green shapes, then the same shapes dry
        ppath = f"{path}/Prototypes/Leaf_{v}"
        pts, fcounts, fidx = leaf_outline(v % PROTOTYPES)
        m = _spec(layer, ppath, "Mesh")
        _apply_api(m, "MaterialBindingAPI")
        _attr(m, "points", Sdf.ValueTypeNames.Point3fArray, vec3f_array(pts))
        _attr(m, "faceVertexCounts", Sdf.ValueTypeNames.IntArray, int_array(fcounts))
        _attr(m, "faceVertexIndices", Sdf.ValueTypeNames.IntArray, int_array(fidx))
        _attr(m, "normals", Sdf.ValueTypeNames.Normal3fArray, vec3f_array(np.tile([0.0, 0.0, 1.0], (len(pts), 1))),
              interpolation="vertex")
        _attr(m, "doubleSided", Sdf.ValueTypeNames.Bool, True, uniform=True)
        _attr(m, "subdivisionScheme", Sdf.ValueTypeNames.Token, "none", uniform=True)
        _attr(m, "extent", Sdf.ValueTypeNames.Float3Array, vec3f_array(np.stack([pts.min(0), pts.max(0)])))
        colour = LEAF_COLOR if v < PROTOTYPES else DEAD_LEAF_COLOR
        _attr(m, "primvars:displayColor", Sdf.ValueTypeNames.Color3fArray,
              Vt.Vec3fArray([Gf.Vec3f(*colour)]), interpolation="constant")
        _rel(m, "material:binding", [f"{mats}/IvyLeaf" if v < PROTOTYPES else f"{mats}/IvyLeafDry"])
        protos.append(ppath)
    _rel(spec, "prototypes", protos)
    pos = leaves.pos[sel]
    _attr(spec, "positions", Sdf.ValueTypeNames.Point3fArray, vec3f_array(pos))
    quat = np.ascontiguousarray(leaves.quat[sel], np.float16)
    _attr(spec, "orientations", Sdf.ValueTypeNames.QuathArray, Vt.QuathArray.FromNumpy(quat))
    size = leaves.size[sel]
    pad = float(size.max())
    _attr(spec, "extent", Sdf.ValueTypeNames.Float3Array,
          vec3f_array(np.stack([pos.min(axis=0) - pad, pos.max(axis=0) + pad])))
    sc_attr = _attr(spec, "scales", Sdf.ValueTypeNames.Float3Array)
    pi_attr = _attr(spec, "protoIndices", Sdf.ValueTypeNames.IntArray, int_array(leaves.proto[sel]))
    node = leaves.node[sel]
    doom = g.doom[node]
    fell = None if g.fell is None else g.fell[node]
    hardy = None if leaves.hardy is None else leaves.hardy[sel]
    sub = Leaves(node, pos, leaves.quat[sel], size, leaves.birth[sel], leaves.proto[sel], hardy)
    samples = _Samples(layer, sc_attr.path, vec3f_array)
    kinds = _Samples(layer, pi_attr.path, int_array)
    settled = _settled(sub.birth, doom, LEAF_GROW_YEARS, plant.wither_years)
    browns = bool(np.isfinite(doom).any())
    for year, tc in _years_until(years, timecodes, settled):
        s = np.ascontiguousarray(np.repeat((size * leaf_scale(sub, doom, year, plant.wither_years, fell))[:, None],
                                           3, axis=1), np.float32)
        samples.add(tc, s)
        if browns:  # only plants that lose a stem get time-sampled prototypes
            kinds.add(tc, np.where(leaf_dead(doom, year, plant.wither_years), sub.proto + PROTOTYPES,
                                   sub.proto).astype(np.int32))
    stats["leaves"] += len(sel)
