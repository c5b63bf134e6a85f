"""Scene discovery: which prims are buildings and their parts, the ground, trees and props.

Authored schema wins (``RuinRoleAPI``'s ``ruin:role``, inherited from the nearest ancestor;
``RuinDestructibleAPI`` marks a building; ``RuinGrowthAPI`` a tree); an ``--include`` of an exact
prim path makes that prim a building. Elsewhere names are hints and geometry decides
(``ruinkit.discovery.geometry``); ``ruinkit apply --dry-run`` shows why each prim got its role.

1. Guides, cameras, lights, prims under a role of ``ignore`` and non-geometric prims
   (materials, shaders) are skipped.
2. **Buildings**, bottom-up over the prim tree. A mesh, or a group of meshes, is building-like
   when it stands on the floor at least 2.2 m tall and 1.5 m wide, walled on three sides or more
   and covered from above. A prim that holds two or more buildings is a container, whatever its
   name or ``kind`` (a street marked ``component`` is no building). Otherwise a prim is the
   building when it is building-like, or when its name has a building word (building, house,
   casa, haus, barn, ...: ``BUILDING_WORDS``), or it is the outermost prim around one building
   whose other content is small (an asset's root with its doors and windows). One mesh holding
   several building-like clusters of connected pieces (a merged block) is reported as one
   building with ``merged`` set, and a ``Split`` in ``SceneInfo.splits``; so is a
   PointInstancer of buildings (skipped itself: ruining its prototype would change every
   copy). ``ruinkit.discovery.split`` makes those changes in a layer of their own (one building
   per cluster; one prim per ruined instance) and discovers again. Buildings inside scene-graph
   instances are ruined one by one (fracture de-instances each ruined instance; a note says so).
3. A building's **parts** are its Mesh prims; roles come from ``ruinkit.discovery.roles``: the
   authored role, the names of the part and its ancestors, its material (names in many
   languages, then opacity), then its geometry relative to the building. Doors, windows and
   glass are ``small``; the rest ``large``, except parts under 1.5 m across.
4. **Trees**: an Xformable (not a ``group``) named with a tree word, or with RuinGrowthAPI.
5. **Ground**: outside buildings, the outermost prim without trees whose geometry lies like
   the ground (mostly upward-facing area near its bottom, large, low); a ground word in the
   name lowers the bar but never makes a prim that holds a building ground. Failing that, the
   large, flat, lowest mesh.
6. Everything else with meshes is a **prop** (its outermost model, or the mesh itself).

Doubtful results (no building in a scene with meshes, most of the area ground or props, a
refused instancer) are listed in ``SceneInfo.warnings`` with the likely candidates and the fix.
"""

from __future__ import annotations

import contextlib
import fnmatch
import gc
import logging
from dataclasses import dataclass, field

import numpy as np
from pxr import Usd, UsdGeom, UsdShade

from ruinkit import tokens
from ruinkit.discovery import geometry as G
from ruinkit.discovery import roles as R
from ruinkit.discovery.split import Split
from ruinkit.discovery.words import (BUILDING_WORDS, GROUND_WORDS, PART_WORDS, TREE_WORDS,  # noqa: F401
                                     name_tokens, part_word, word_match)
from ruinkit.params import nearest_authored

log = logging.getLogger("ruinkit.scene")
SMALL_SIZE_M = 1.5
_word_match = word_match  # older name


@dataclass
class Part:
    path: str
    role: str
    category: str  # "small" or "large"
    why: str = ""  # how the role was found (shown by --dry-run)


@dataclass
class Building:
    path: str
    parts: list[Part] = field(default_factory=list)
    why: str = ""
    instance: str | None = None  # the instance root it sits in, when it is scene-graph instanced
    merged: int = 0  # > 1: one mesh holding this many building-like clusters


@dataclass
class SceneInfo:
    """What discovery found. Paths are strings; every list is sorted by path."""

    up_axis: str = "Y"
    meters_per_unit: float = 1.0
    buildings: list[Building] = field(default_factory=list)
    ground: list[str] = field(default_factory=list)
    trees: list[str] = field(default_factory=list)
    vegetation: list[str] = field(default_factory=list)
    props: list[str] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (path, why)
    reasons: dict = field(default_factory=dict)  # path -> why it is ground, a tree or a prop
    warnings: list[str] = field(default_factory=list)  # doubtful results, with the fix
    notes: list[str] = field(default_factory=list)  # things a user should know (de-instancing)
    splits: list = field(default_factory=list)  # changes of structure to make first (discovery.split.Split)

    @property
    def up_index(self) -> int:
        return 2 if self.up_axis == "Z" else 1

    def building_of(self, path: str) -> Building | None:
        for b in self.buildings:
            if path == b.path or path.startswith(b.path + "/"):
                return b
        return None

    def summary_lines(self, why: bool = False) -> list[str]:
        """One line per finding; with ``why``, each building's parts and every reason."""
        lines = [f"up axis {self.up_axis}, {self.meters_per_unit:g} m per unit"]
        for b in self.buildings:
            roles = {}
            for p in b.parts:
                roles[p.role] = roles.get(p.role, 0) + 1
            desc = ", ".join(f"{n} {r}" for r, n in sorted(roles.items()))
            lines.append(f"building {b.path}: {len(b.parts)} part(s) ({desc})" + (f"  <- {b.why}" if why and b.why else ""))
            if why:
                for p in b.parts:
                    lines.append(f"    {p.role:<7} {p.category:<5} {p.path}  <- {p.why}")
        for label, items in (("ground", self.ground), ("tree", self.trees),
                             ("vegetation", self.vegetation), ("prop", self.props)):
            for path in items:
                reason = self.reasons.get(path) if why else None
                lines.append(f"{label} {path}" + (f"  <- {reason}" if reason else ""))
        for path, reason in self.skipped:
            lines.append(f"skipped {path}: {reason}")
        return lines


def authored_role(prim: Usd.Prim) -> str | None:
    """The nearest authored ``ruin:role`` on the prim or its ancestors (``auto`` is not a role)."""
    value, _ = nearest_authored(prim, tokens.ROLE, skip=("auto",))
    return None if value is None else str(value)


def part_role(prim: Usd.Prim, building_path: str) -> str:
    """The role a prim of a building gives itself: its authored ``ruin:role``, else its or its
    ancestors' names, else its material. For code that reads a stage without a discovery
    result (metrics, plugins' own reads); ``ctx.scene`` roles also use the building's geometry
    and are the ones to prefer where they are at hand."""
    role = authored_role(prim)
    if role in tokens.PART_ROLES:
        return role
    found = R.from_names(prim, building_path) or R.from_material(*R.Materials().of(prim))
    return found[0] if found else "part"


def _own_role(prim: Usd.Prim) -> str | None:
    attr = prim.GetAttribute(tokens.ROLE)
    if attr and attr.HasAuthoredValue():
        v = str(attr.Get())
        return None if v == "auto" else v
    return None


def _category_authored(prim: Usd.Prim) -> str | None:
    value, _ = nearest_authored(prim, "ruin:destructible:category", skip=("auto",))
    return None if value is None else str(value)


def _category(role: str, md) -> str:
    if role in tokens.SMALL_ROLES:
        return "small"
    if role in ("wall", "floor", "roof"):
        return "large"
    return "small" if _diagonal(md) < SMALL_SIZE_M else "large"


def _diagonal(md) -> float:
    if md is None:
        return 0.0
    return float(np.linalg.norm(md.geom.size))


_SKIP_TYPES: dict = {}


def _skip_type(prim: Usd.Prim) -> bool:
    """Cameras, lights and non-geometric prims (materials, shaders, subsets), by type name."""
    t = prim.GetTypeName()
    if t not in _SKIP_TYPES:
        _SKIP_TYPES[t] = bool(t) and (prim.IsA(UsdGeom.Camera) or t.endswith("Light")
                                      or not prim.IsA(UsdGeom.Imageable))
    return _SKIP_TYPES[t]


_TYPES: dict = {}


def _type(prim: Usd.Prim) -> str:
    """"mesh", "instancer", "skip" (cameras, lights, non-geometric prims) or "" for a prim, by
    its type name (cached: IsA is slow)."""
    t = prim.GetTypeName()
    if t not in _TYPES:
        _TYPES[t] = ("skip" if _skip_type(prim) else "mesh" if prim.IsA(UsdGeom.Mesh)
                     else "instancer" if prim.IsA(UsdGeom.PointInstancer) else "")
    return _TYPES[t]


def _guide(prim: Usd.Prim) -> bool:
    purpose = prim.GetAttribute("purpose")
    return bool(purpose) and purpose.HasAuthoredValue() and purpose.Get() in (UsdGeom.Tokens.guide,
                                                                               UsdGeom.Tokens.proxy)


def _skip(prim: Usd.Prim) -> bool:
    return _skip_type(prim) or _guide(prim) or _own_role(prim) == "ignore"


def _meshes_under(prim: Usd.Prim) -> list[Usd.Prim]:
    it = iter(Usd.PrimRange(prim, Usd.TraverseInstanceProxies()))
    out = []
    for p in it:
        if _skip(p) or p.IsA(UsdGeom.PointInstancer):
            it.PruneChildren()
            continue
        if p.IsA(UsdGeom.Mesh):
            out.append(p)
    return out


def visible_meshes(root: Usd.Prim) -> list[Usd.Prim]:
    """Mesh prims under ``root`` (itself included) that stand in the scene: not guides or
    proxies, and not the prototypes of a PointInstancer (they are only placed by it). A Mesh's
    children are not visited: they are its GeomSubsets (gprims do not nest, as
    :mod:`ruinkit.standing` reads them too), thousands on a fractured building."""
    return [p for p, _ in walk_meshes(root)]


_OTHER, _MESH, _PRUNE = 0, 1, 2
_HIDING_PURPOSES = (UsdGeom.Tokens.guide, UsdGeom.Tokens.proxy)


def walk_meshes(root: Usd.Prim, *, instance_proxies: bool = False, skip_invisible: bool = False,
                skip_materials: bool = False) -> list[tuple[Usd.Prim, list]]:
    """Mesh prims under ``root`` (itself included), each with its authored property names:
    the one walk of the core's mesh readers (:func:`visible_meshes`, :mod:`ruinkit.standing`).

    Left out: meshes whose purpose, or an ancestor's (from ``root`` down), is guide or proxy;
    a PointInstancer's subtree (its prototypes are only placed by it); with
    ``skip_invisible``, meshes that are or sit below an invisible prim; with
    ``skip_materials``, anything inside a Material. A Mesh's children (GeomSubsets) are not
    visited.

    A ruin has five prims for every mesh (physics joints, subsets, curves), so each prim is
    only asked its type name (its kind cached per name) and purpose and visibility are read
    on the meshes and their ancestors (memoised), and only where authored (neither
    attribute's fallback hides anything).
    """
    kinds: dict = {}
    hidden = {root.GetPath().GetParentPath(): False}
    out = []
    it = iter(Usd.PrimRange(root, Usd.TraverseInstanceProxies()) if instance_proxies else Usd.PrimRange(root))
    for p in it:
        name = p.GetTypeName()
        kind = kinds.get(name)
        if kind is None:
            prune = p.IsA(UsdGeom.PointInstancer) or (skip_materials and p.IsA(UsdShade.Material))
            kind = kinds[name] = _PRUNE if prune else _MESH if p.IsA(UsdGeom.Mesh) else _OTHER
        if kind == _OTHER:
            continue
        it.PruneChildren()
        if kind == _PRUNE:
            continue
        names = p.GetAuthoredPropertyNames()
        if _hides(p, names, skip_invisible) or _hidden_within(p.GetParent(), hidden, skip_invisible):
            continue
        out.append((p, names))
    return out


def _hides(prim: Usd.Prim, names, invisible: bool) -> bool:
    if "purpose" not in names and not (invisible and "visibility" in names):
        return False
    img = UsdGeom.Imageable(prim)
    if not img:
        return False
    if img.GetPurposeAttr().Get() in _HIDING_PURPOSES:
        return True
    return invisible and img.GetVisibilityAttr().Get() == UsdGeom.Tokens.invisible


def _hidden_within(prim: Usd.Prim, memo: dict, invisible: bool) -> bool:
    """``prim`` or an ancestor of it below the walk's root hides what is under it."""
    path = prim.GetPath()
    chain = []
    while path not in memo:
        chain.append((path, prim))
        prim = prim.GetParent()
        path = path.GetParentPath()
    value = memo[path]
    for path, prim in reversed(chain):
        value = value or _hides(prim, prim.GetAuthoredPropertyNames(), invisible)
        memo[path] = value
    return value


def _matches(path: str, patterns) -> bool:
    return any(fnmatch.fnmatchcase(path, pat) or fnmatch.fnmatchcase(path, pat.rstrip("/") + "/*")
               for pat in patterns)


# ---------------------------------------------------------------------------------------------
# The prim tree, summarised bottom-up
# ---------------------------------------------------------------------------------------------


class _Node:
    __slots__ = ("prim", "path", "parent", "children", "mesh", "fixed", "geom", "units", "building",
                 "why", "merged", "has_tree", "instancer", "role", "category", "inside", "gl", "ground_ok", "has_mesh", "small", "clusters")

    def __init__(self, prim, path, parent):
        self.prim, self.path, self.parent = prim, path, parent
        self.children: list[_Node] = []
        self.mesh = None  # MeshData of a Mesh prim
        self.fixed = None  # an authored or forced classification
        self.geom = None  # all geometry below (buildings, ground, props alike)
        self.units = 0  # buildings below (this one included)
        self.building = False
        self.why = ""
        self.merged = 0
        self.has_tree = False
        self.instancer = False
        self.role = None  # nearest authored ruin:role (own or inherited)
        self.category = None  # nearest authored ruin:destructible:category
        self.inside = parent is not None and (parent.inside or parent.fixed == "building")
        self.gl = None  # ground_like(...) of this node, once asked
        self.ground_ok = True  # every child is ground too, or small beside it
        self.has_mesh = False  # a Mesh prim at or below it, readable or not
        self.small = ""  # why a mesh is too small or thin for a building (found for all at once)
        self.clusters = None  # a merged block's building cluster of each triangle (-1: none)


class _Discovery:
    def __init__(self, stage: Usd.Stage, include, exclude):
        self.stage = stage
        self.up_axis = str(UsdGeom.GetStageUpAxis(stage))
        self.up = 2 if self.up_axis == "Z" else 1
        self.mpu = float(UsdGeom.GetStageMetersPerUnit(stage)) or 1.0
        self.include, self.exclude = list(include or ()), list(exclude or ())
        self.forced = {p for p in self.include if not any(c in p for c in "*?[")}
        self.reader = G.MeshReader(self.up, self.mpu)
        self.materials = R.Materials()
        self.info = SceneInfo(up_axis=self.up_axis, meters_per_unit=self.mpu)
        self.floor = 0.0
        self.leftover: list[_Node] = []
        self._instance_counts: dict = {}  # prototype path -> its number of instances
        self.by_shape: list = []  # (part, its node, its building's geometry): roles from geometry, done at once

    # -- building the tree --------------------------------------------------------------------

    def build(self, root: Usd.Prim) -> list[_Node]:
        """Nodes of the prims under ``root``, parents before children (one ``PrimRange``, pruned
        below skipped prims, instancers and prims of a fixed non-building role)."""
        order: list[_Node] = []
        meshes = []
        nodes: dict = {}
        it = iter(Usd.PrimRange(root, Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)))
        if root.IsPseudoRoot():
            next(it)
        for prim in it:
            t = _type(prim)
            if t == "skip":
                it.PruneChildren()
                continue
            props = prim.GetAuthoredPropertyNames()
            if "purpose" in props and _guide(prim):
                it.PruneChildren()
                continue
            role = _own_role(prim) if tokens.ROLE in props else None
            if role == "ignore":
                it.PruneChildren()
                continue
            path = prim.GetPath()
            parent = nodes.get(path.GetParentPath())
            node = nodes[path] = _Node(prim, str(path), parent)
            if parent is not None:
                parent.children.append(node)
            order.append(node)
            self._fix(node, role, "ruin:destructible:category" in props)
            if t == "instancer":
                node.instancer = True
                it.PruneChildren()
                continue
            if t == "mesh":
                meshes.append(node)
                node.has_mesh = True
            if node.fixed in ("ground", "prop", "tree", "vegetation"):
                it.PruneChildren()
        self.reader.read_many([n.prim for n in meshes])
        cache = self.reader.cache
        for n in meshes:
            n.mesh = cache.get(n.prim.GetPath())
        for n in order:
            if n.fixed in ("ground", "prop", "tree", "vegetation"):
                n.geom = G.Geom.merge(self._geoms(n.prim))
        return order

    def _geoms(self, prim):
        meshes = _meshes_under(prim)
        self.reader.read_many(meshes)
        return [md.geom for m in meshes if (md := self.reader.cache.get(m.GetPath())) is not None]

    def _fix(self, node: _Node, role=False, has_category=True) -> None:
        prim = node.prim
        if role is False:
            role = _own_role(prim)
        up = node.parent
        node.role = role if role is not None else (up.role if up is not None else authored_role(prim))
        cat = prim.GetAttribute("ruin:destructible:category") if has_category else None
        cat = str(cat.Get()) if cat and cat.HasAuthoredValue() else None
        node.category = cat if cat not in (None, "auto") else (up.category if up is not None else _category_authored(prim))
        schemas = prim.GetAppliedSchemas()
        if node.path in self.forced:
            node.fixed, node.why = "building", "--include names it"
        elif role == "building" or tokens.DESTRUCTIBLE_API in schemas:
            inherited = node.parent is not None and node.parent.fixed == "building"
            if not inherited:
                node.fixed = "building"
                node.why = "authored ruin:role" if role == "building" else "RuinDestructibleAPI"
        elif role in ("ground", "prop", "tree", "vegetation"):
            node.fixed, node.why = role, "authored ruin:role"
        elif tokens.GROWTH_API in schemas:
            node.fixed, node.why = "tree", "RuinGrowthAPI"
        elif (word_match(prim.GetName(), TREE_WORDS) and prim.IsA(UsdGeom.Xformable)
              and Usd.ModelAPI(prim).GetKind() != "group" and not self._has_building_word(prim)):
            if _meshes_under(prim) or prim.IsA(UsdGeom.Gprim) or prim.IsA(UsdGeom.PointInstancer):
                node.fixed, node.why = "tree", f"name {prim.GetName()!r}"

    @staticmethod
    def _has_building_word(prim) -> bool:
        """A building word and no part word: "Silo_House" is one, "Barn_Door" is a barn's door."""
        name = prim.GetName()
        return word_match(name, BUILDING_WORDS, plural=False, compound=True) and part_word(name) is None

    # -- deciding, bottom-up -------------------------------------------------------------------

    def decide(self, order: list[_Node]) -> None:
        geoms = [n.mesh.geom for n in order if n.mesh is not None] + [n.geom for n in order if n.fixed and n.geom]
        self.floor = min((g.lo[self.up] for g in geoms if g is not None), default=0.0)
        # large flat meshes (terrain, slabs, road tiles): what a building may stand on, at any height
        flat = [n.mesh.geom for n in order if n.mesh is not None and n.mesh.geom.cap_sum >= 0.4 * n.mesh.geom.area
                and n.mesh.geom.cap_sum * self.mpu ** 2 >= G.MIN_GROUND_AREA_M2]
        self._support_lo = np.array([g.lo for g in flat]).reshape(-1, 3)
        self._support_hi = np.array([g.hi for g in flat]).reshape(-1, 3)
        self._quick_verdicts([n for n in order if n.mesh is not None and not n.children])
        for node in reversed(order):
            own = [node.mesh.geom] if node.mesh is not None else []
            if node.geom is None:
                node.geom = G.Geom.merge(own + [c.geom for c in node.children])
            node.has_tree = node.fixed == "tree" or any(c.has_tree for c in node.children)
            node.has_mesh = node.has_mesh or any(c.has_mesh for c in node.children)
            if node.instancer:
                self._instancer(node)
                continue
            if node.fixed == "building":
                node.units, node.building = 1, True
                continue
            node.ground_ok = not node.inside and self._ground_children(node)
            if node.fixed or node.inside:
                continue
            self._decide(node)

    def _quick_verdicts(self, leaves: list[_Node]) -> None:
        """The first tests of ``building_like`` and ``ground_like`` for all single meshes at once, as
        arrays: most parts of most buildings fail them (too low or thin for a building; too little
        area facing up for the ground), and a city has tens of thousands."""
        leaves = [n for n in leaves if n.mesh.geom.area > 0]
        if not leaves:
            return
        up, mpu = self.up, self.mpu
        h0, h1 = [i for i in range(3) if i != up]
        ext = np.array([n.mesh.geom.size for n in leaves])
        area = np.array([n.mesh.geom.area for n in leaves])
        cap = np.array([n.mesh.geom.cap_sum for n in leaves])
        H = ext[:, up] * mpu
        w = np.minimum(ext[:, h0], ext[:, h1]) * mpu
        low, thin = H < G.MIN_BUILDING_HEIGHT_M, w < G.MIN_BUILDING_WIDTH_M
        flatless = cap < 0.2 * area  # fails ground_like's share test, named or not
        for i in np.nonzero(low | thin | flatless)[0].tolist():
            n = leaves[i]
            if low[i]:
                n.small = f"{H[i]:.1f} m tall (a building is at least {G.MIN_BUILDING_HEIGHT_M:g} m)"
            elif thin[i]:
                n.small = f"{w[i]:.1f} m wide (a building is at least {G.MIN_BUILDING_WIDTH_M:g} m)"
            if flatless[i]:
                n.gl = (False, f"{cap[i] / area[i]:.0%} of its area faces up")

    def _decide(self, node: _Node) -> None:
        prim, up, mpu = node.prim, self.up, self.mpu
        named = self._has_building_word(prim)
        s = sum(c.units for c in node.children)
        if node.mesh is not None and not node.children:
            like, why = (False, node.small) if node.small else self._building_like(node.geom)
            if len(node.mesh.piece_area) >= 2 and _could_be_block(node.geom, up, mpu):
                clusters = G.building_clusters(node.mesh, up, mpu, self._floor_under(node.geom))
                if len(clusters) >= 2:
                    node.units, node.building, node.merged = len(clusters), True, len(clusters)
                    node.clusters = np.full(len(node.mesh.tris), -1, np.int64)
                    for k, mask in enumerate(clusters):
                        node.clusters[mask] = k
                    node.why = f"one mesh holding {len(clusters)} building-like clusters of pieces (a merged block)"
                    return
            if like or (named and _big_enough(node.geom, up, mpu)):
                node.units, node.building = 1, True
                node.why = why if like else f"name {prim.GetName()!r}"
            else:
                node.why = why
            return
        if s >= 2:
            node.units = s
            node.why = f"holds {s} buildings"
            return
        can_be = prim.IsA(UsdGeom.Xformable) or not prim.GetTypeName() or Usd.ModelAPI(prim).IsModel()
        kind = Usd.ModelAPI(prim).GetKind()
        grouping = (kind in ("group", "assembly") or prim.IsA(UsdGeom.Scope)
                    or (not named and word_match(prim.GetName(), BUILDING_WORDS)))  # "Buildings"
        if s == 1 and can_be and (named or not grouping):
            inner = next(c for c in node.children if c.units)
            rest = [c.geom for c in node.children if not c.units and c.geom is not None]
            rest_area = sum(g.area for g in rest)
            ground_rest = any(self._ground_like(c)[0] for c in node.children if not c.units and c.geom is not None)
            if named or kind == "component":
                node.units, node.building = 1, True
                node.why = (f"name {prim.GetName()!r}" if named else "kind component") + f", around {inner.path}"
                return
            attached = all(_touch(g, inner.geom, up, 0.5 / mpu) for g in rest)
            if not ground_rest and not node.has_tree and (attached or rest_area <= 0.1 * max(inner.geom.area, 1e-300)):
                node.units, node.building = 1, True
                core = inner.why.split(": ", 1)[1] if inner.why.startswith("the outermost prim") else inner.why
                node.why = f"the outermost prim around one building: {core}"
                return
            node.units = 1
            node.why = "holds one building and more"
            return
        node.units = s
        if s or not can_be or node.geom is None:
            return
        like, why = self._building_like(self._solid_geom(node))
        if like:
            n = self._clusters(node)
            if n >= 2:
                node.why = f"its meshes form {n} building-like clusters with no prim of their own"
                self.info.warnings.append(
                    f"{node.path}: its meshes form {n} building-like clusters that share no prim of their own; "
                    f"put each under an Xform (or give it ruin:role = \"building\") to ruin them")
                return
            node.units, node.building, node.why = 1, True, f"its meshes {why}"
        elif named and _big_enough(node.geom, up, mpu) and not self._ground_like(node)[0]:
            node.units, node.building, node.why = 1, True, f"name {prim.GetName()!r} (geometry: {why})"
        else:
            node.why = why

    def _solid_geom(self, node: _Node):
        """A group's geometry without the ground-like meshes below it (a house's plot tile)."""
        geoms, dropped = [], False
        for c in node.children:
            if c.geom is None:
                continue
            if c.mesh is not None and not c.children and self._ground_like(c)[0]:
                dropped = True
                continue
            geoms.append(c.geom)
        if not dropped and node.mesh is None:
            return node.geom  # the same meshes: no second merge
        if node.mesh is not None:
            geoms.append(node.mesh.geom)
        return G.Geom.merge(geoms)

    def _clusters(self, node: _Node) -> int:
        """How many building-like clusters the meshes below ``node`` form."""
        leaves = [n for n in _walk(node) if n.mesh is not None]
        if len(leaves) < 2:
            return 1
        lo = np.array([n.mesh.geom.lo for n in leaves])
        hi = np.array([n.mesh.geom.hi for n in leaves])
        lab = G.box_clusters(lo, hi, self.up, 0.3 / self.mpu)
        if (lab == lab[0]).all():
            return 1
        count = 0
        for c in np.unique(lab):
            g = G.Geom.merge([leaves[i].mesh.geom for i in np.nonzero(lab == c)[0]])
            if self._building_like(g)[0]:
                count += 1
        return max(count, 1)

    def _ground_children(self, node: _Node) -> bool:
        """A group is ground only if each of its children is ground too, or small beside it
        (a lamp post on a road tile): a scene's root never is."""
        for c in node.children:
            if c.fixed == "skipped" or c.instancer:
                return False
            if c.geom is None:
                if c.has_mesh:  # meshes that cannot be read: not known to be ground
                    return False
                continue
            if c.geom.area <= 0.1 * node.geom.area and not G.house_shaped(c.geom, self.up, self.mpu):
                continue
            if not c.ground_ok or not self._ground_like(c)[0]:
                return False
        return True

    def _building_like(self, g):
        like, why = G.building_like(g, self.up, self.mpu, self.floor)
        if not like and why.startswith("floats"):  # above the lowest point: on a terrain's hill?
            floor = self._floor_under(g)
            if floor != self.floor:
                like, why = G.building_like(g, self.up, self.mpu, floor)
        return like, why

    def _floor_under(self, g) -> float:
        """The height ``g`` stands at when a large flat mesh under its footprint spans its bottom
        (a terrain with hills and pits, a plinth), else the lowest point of the scene."""
        if g is None or not len(self._support_lo):
            return self.floor
        h = [i for i in range(3) if i != self.up]
        tol = G.STAND_TOLERANCE_M / self.mpu
        lo, hi = self._support_lo, self._support_hi
        over = np.all(lo[:, h] <= g.hi[h], axis=1) & np.all(g.lo[h] <= hi[:, h], axis=1)
        # strictly below its bottom (a slab of its own is no support) and reaching up to it
        spans = over & (lo[:, self.up] < g.lo[self.up] - 0.05 / self.mpu) & (g.lo[self.up] <= hi[:, self.up] + tol)
        return float(g.lo[self.up]) if spans.any() else self.floor

    def _ground_like(self, node: _Node):
        if node.gl is None:
            named = word_match(node.prim.GetName(), GROUND_WORDS)
            node.gl = G.ground_like(node.geom, self.up, self.mpu, self.floor, named)
        return node.gl

    def _instancer(self, node: _Node) -> None:
        pi = UsdGeom.PointInstancer(node.prim)
        protos = [self.stage.GetPrimAtPath(t) for t in pi.GetPrototypesRel().GetTargets()]
        bad = []
        for proto in protos:
            if not proto:
                continue
            sub = _Discovery(self.stage, (), ())
            sub.reader = self.reader
            order = [_Node(proto, str(proto.GetPath()), None)]
            sub._fix(order[0])
            order[0].mesh = self.reader.read(proto) if proto.IsA(UsdGeom.Mesh) else None
            for child in proto.GetFilteredChildren(Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)):
                order += sub.build_under(child, order[0])
            sub.decide(order)
            if order[0].units or self._has_building_word(proto):
                bad.append(str(proto.GetPath()))
        if bad:
            count = len(pi.GetProtoIndicesAttr().Get() or [])
            why = (f"a PointInstancer placing {count} copies of building prototype(s) {', '.join(bad)}: "
                   f"its prototypes are not ruined, since that would change all their copies at once")
            self.info.skipped.append((node.path, why))
            targets = [str(t) for t in pi.GetPrototypesRel().GetTargets()]
            split = Split("instancer", node.path, count, prototypes=[targets.index(b) for b in bad])
            split.note = (f"{node.path} is {why}; `ruinkit apply` de-instances each instance it ruins (a prim of "
                          f"its own referencing the prototype, in its discovery layer; --include/--exclude pick "
                          f"them) and leaves the others instanced")
            self.info.splits.append(split)
            node.fixed = "skipped"
        elif node.fixed is None:
            node.fixed, node.why = "prop", "a PointInstancer of non-building prototypes"

    def build_under(self, prim, parent):
        sub_root = _Node(parent.prim, parent.path, None)
        stack = [(prim, parent)]
        order = []
        pred = Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)
        while stack:
            p, par = stack.pop()
            if _skip(p):
                continue
            node = _Node(p, str(p.GetPath()), par)
            par.children.append(node)
            order.append(node)
            self._fix(node)
            if p.IsA(UsdGeom.Mesh):
                node.mesh = self.reader.read(p)
            if p.IsA(UsdGeom.PointInstancer):
                node.instancer = True
                continue
            stack.extend((c, node) for c in reversed(p.GetFilteredChildren(pred)))
        del sub_root
        return order

    # -- reporting, top-down -------------------------------------------------------------------

    def collect(self, roots: list[_Node]) -> None:
        stack = list(reversed(roots))
        while stack:
            node = stack.pop()
            if node.fixed == "skipped":
                continue
            if node.building:
                self._add_building(node)
                continue
            if node.units:
                stack.extend(reversed(node.children))
                continue
            self._rest(node, stack)

    def _rest(self, node: _Node, stack) -> None:
        info = self.info
        if node.fixed in ("tree", "vegetation"):
            (info.trees if node.fixed == "tree" else info.vegetation).append(node.path)
            info.reasons[node.path] = node.why
            return
        if node.fixed == "ground":
            info.ground.append(node.path)
            info.reasons[node.path] = node.why
            return
        if node.fixed == "prop":
            info.props.append(node.path)
            info.reasons[node.path] = node.why
            return
        if node.geom is not None and not node.has_tree and node.ground_ok:
            like, why = self._ground_like(node)
            if like:
                info.ground.append(node.path)
                info.reasons[node.path] = f"lies like the ground: {why}"
                return
        if node.mesh is not None:
            self.leftover.append(node)
        stack.extend(reversed(node.children))

    def _add_building(self, node: _Node) -> None:
        info = self.info
        path = node.path
        below = list(_walk(node))
        meshes = [n for n in below if (n.mesh is not None or n.prim.IsA(UsdGeom.Mesh)) and not n.instancer]
        # its geometry is the sum of its meshes', node.geom already, unless a prim below has a fixed role
        whole = all(n.fixed in (None, "building") for n in below)
        if not meshes:
            info.skipped.append((path, "building without meshes"))
            return
        # a merged block is split when any of its buildings-to-be is included (they are named so)
        named = [path] + ([f"{path}_split/Building_{k:02d}" for k in range(node.merged)] if node.merged else [])
        if (self.include and not any(_matches(p, self.include) for p in named)) or _matches(path, self.exclude):
            info.props.append(path)
            info.reasons[path] = "a building left out by --include/--exclude"
            return
        b = Building(path, why=node.why, merged=node.merged)
        bgeom = None
        for m in meshes:
            found = self._part_role(m, path)
            if found is None:  # from its shape, for all parts at once in finish()
                if bgeom is None:
                    bgeom = node.geom if whole else G.Geom.merge([m.mesh.geom for m in meshes if m.mesh is not None])
                part = Part(m.path, "part", "")
                self.by_shape.append((part, m, bgeom))
            else:
                part = Part(m.path, found[0], m.category or _category(found[0], m.mesh), found[1])
            b.parts.append(part)
        b.parts.sort(key=lambda p: p.path)
        inst = _instance_root(node.prim)
        if inst is not None:
            b.instance = str(inst.GetPath())
            proto = inst.GetPrototype()
            key = proto.GetPath() if proto else None
            if key not in self._instance_counts:  # GetInstances() makes a prim object per instance: once each
                self._instance_counts[key] = len(proto.GetInstances()) if proto else 1
            n = self._instance_counts[key]
            info.notes.append(f"{b.path} is scene-graph instanced ({b.instance}, one of {n} instance(s) of one "
                              f"prototype): fracture de-instances {b.instance} so that only it is ruined")
        if node.merged and node.clusters is not None and not node.prim.IsInstanceProxy():
            split = Split("merged", path, node.merged, node.clusters)
            split.note = (f"{path}: one mesh holds {node.merged} building-like clusters (a merged block); "
                          f"`ruinkit apply` splits it into one building each, in its discovery layer")
            info.splits.append(split)
        elif node.merged:
            info.warnings.append(
                f"{path}: one mesh holds {node.merged} building-like clusters (a merged block) inside a scene-graph "
                f"instance; it is ruined as one building. Split it into one mesh per building to give each its own "
                f"collapse")
        info.buildings.append(b)

    def _part_role(self, m: _Node, building_path: str) -> tuple[str, str] | None:
        """The role a part's authored role, names or material give it; None: its shape decides."""
        role = m.role
        if role in tokens.PART_ROLES:
            return role, "authored ruin:role"
        n = m
        while n is not None and n.path != building_path:
            role = part_word(n.prim.GetName())
            if role:
                return role, f"name {n.prim.GetName()!r}"
            n = n.parent
        found = R.from_material(*self.materials.of(m.prim))
        if found:
            return found
        if m.mesh is None:
            return "part", "no readable geometry"
        return None

    def _roles_by_shape(self) -> None:
        todo, self.by_shape = self.by_shape, []
        found = R.from_geometry_many([m.mesh for _, m, _ in todo], [bg for _, _, bg in todo], self.up, self.mpu)
        for (part, m, _), (role, why) in zip(todo, found):
            part.role, part.why = role, why
            part.category = m.category or _category(role, m.mesh)

    def finish(self) -> None:
        info = self.info
        self._roles_by_shape()
        leftover = self.leftover
        if not info.ground and leftover:
            best = _flat_lowest(leftover, self.up)
            if best is not None:
                info.ground.append(best.path)
                info.reasons[best.path] = "the large, flat, lowest mesh"
                leftover = [n for n in leftover if n is not best]
        for path in _prop_roots([n.prim for n in leftover]):
            if path not in info.reasons:
                info.reasons[path] = "not a building, tree or the ground"
            info.props.append(path)
        for lst in (info.ground, info.trees, info.vegetation, info.props):
            lst[:] = sorted(set(lst))
        info.buildings.sort(key=lambda b: b.path)


def _touch(a, b, up: int, tol: float) -> bool:
    """Whether two boxes' footprints touch (within ``tol``)."""
    h = [i for i in range(3) if i != up]
    return bool(np.all(a.lo[h] <= b.hi[h] + tol) and np.all(b.lo[h] <= a.hi[h] + tol))


def _big_enough(g, up: int, mpu: float) -> bool:
    """A named building must still be a metre tall and a metre across (not a "House_Sign")."""
    if g is None:
        return False
    h = [i for i in range(3) if i != up]
    return g.size[up] * mpu >= 1.0 and max(g.size[h]) * mpu >= 1.0


def _could_be_block(g, up: int, mpu: float) -> bool:
    """Big enough to hold two buildings side by side."""
    if g is None:
        return False
    h = [i for i in range(3) if i != up]
    return g.size[up] * mpu >= G.MIN_BUILDING_HEIGHT_M and max(g.size[h]) * mpu >= 2 * G.MIN_BUILDING_WIDTH_M


def _walk(node: _Node):
    stack = [node]
    while stack:
        n = stack.pop()
        yield n
        stack.extend(reversed(n.children))


def _instance_root(prim: Usd.Prim) -> Usd.Prim | None:
    p = prim
    while p and not p.IsPseudoRoot():
        if p.IsInstance():
            return p
        if not p.IsInstanceProxy():
            return None
        p = p.GetParent()
    return None


def _flat_lowest(nodes, up) -> "_Node | None":
    best, best_key = None, None
    for n in nodes:
        g = n.mesh.geom if n.mesh is not None else None
        if g is None:
            continue
        ext = g.size
        horiz = [ext[i] for i in range(3) if i != up]
        if min(horiz) <= 0 or ext[up] * 10 > min(horiz):
            continue
        key = (g.hi[up], -horiz[0] * horiz[1])
        if best_key is None or key < best_key:
            best, best_key = n, key
    return best


def _prop_roots(meshes) -> list[str]:
    """The outermost model (kind) above each leftover mesh, else the mesh itself."""
    roots = set()
    for m in meshes:
        root = m
        p = m.GetParent()
        while p and not p.IsPseudoRoot():
            if Usd.ModelAPI(p).GetKind() in ("component", "subcomponent"):
                root = p
            p = p.GetParent()
        roots.add(str(root.GetPath()))
    return sorted(roots)


def _doubts(d: _Discovery, order: list[_Node]) -> None:
    """Warnings for results a user should look at, with the likely candidates and the fix."""
    info = d.info
    meshes = [n for n in order if n.mesh is not None]
    if not meshes:
        return
    fix = ("mark the right prim with ruin:role = \"building\" (RuinRoleAPI), or pass "
           "--include /path/to/it (an exact path forces it)")
    by_path = {n.path: n for n in order}

    def vertical(paths):
        return sum(by_path[p].geom.a_vert for p in paths if p in by_path and by_path[p].geom is not None)

    standing = vertical([b.path for b in info.buildings]) + vertical(info.props) + vertical(info.ground)
    if not info.buildings:
        cands = _candidates(d, order)
        info.warnings.append(f"found no building among {len(meshes)} mesh(es); likely candidates: "
                             + (", ".join(cands) or "none") + f". To ruin one, {fix}")
    elif standing > 0:
        in_b = vertical([b.path for b in info.buildings]) / standing
        if in_b < 0.5:
            cands = _candidates(d, order)
            info.warnings.append(f"only {in_b:.0%} of the scene's walls (vertical surface) are in the "
                                 f"{len(info.buildings)} building(s) found; the rest is ground or props. Likely "
                                 f"missed buildings: " + (", ".join(cands) or "none") + f". To add one, {fix}")
    for b in info.buildings:
        if len(b.parts) > 1 and all(p.role == "part" for p in b.parts):
            info.warnings.append(f"{b.path}: no part role found for any of its {len(b.parts)} parts; "
                                 f"give them ruin:role (wall, floor, roof, door, window, glass)")


def _area(d: _Discovery, b: Building) -> float:
    total = 0.0
    for p in b.parts:
        md = d.reader.cache.get(d.stage.GetPrimAtPath(p.path).GetPath())
        if md is not None:
            total += md.geom.area
    return total


def _candidates(d: _Discovery, order: list[_Node], n: int = 5) -> list[str]:
    taken = {b.path for b in d.info.buildings}
    ground = d.info.ground
    cands = []
    for node in order:
        if node.building or node.units or node.geom is None or node.fixed or node.path in taken:
            continue
        if any(g == node.path or g.startswith(node.path + "/") for g in ground):
            continue
        if node.prim.IsA(UsdGeom.Scope) or node.has_tree:
            continue
        h = node.geom.size[d.up] * d.mpu
        if h < 1.0:
            continue
        cands.append((node.geom.area, node.path, node.why))
    cands.sort(key=lambda c: (-c[0], c[1]))
    out, seen = [], []
    for _, path, why in cands:
        if any(path.startswith(s + "/") for s in seen):
            continue
        seen.append(path)
        out.append(f"{path} ({why})" if why else path)
        if len(out) == n:
            break
    return out


def discover(stage: Usd.Stage, include=(), exclude=()) -> SceneInfo:
    """Classify the stage's prims (see the module docstring for the rules).

    ``include``/``exclude`` are prim-path patterns (fnmatch, ``/Town/House_*``) selecting which
    buildings take part; excluded buildings become props. An include that is an exact path
    (no wildcard) makes that prim a building even where discovery would not.
    """
    with _collector_paused():
        return _discover(stage, include, exclude)


@contextlib.contextmanager
def _collector_paused():
    """Discovery makes a few objects per prim and no cycles; Python's cyclic collector would
    walk all of them hundreds of times in a large scene (13 % of the time of a 1,000-building
    city). It is paused for the call and resumed after, as it was."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def _discover(stage: Usd.Stage, include, exclude) -> SceneInfo:
    d = _Discovery(stage, include, exclude)
    order = d.build(stage.GetPseudoRoot())
    d.decide(order)
    d.materials.prefetch([n.prim for n in order if n.mesh is not None])
    roots = [n for n in order if n.parent is None]
    d.collect(roots)
    d.finish()
    _doubts(d, order)
    d.info.notes += [s.note for s in d.info.splits]
    for w in d.info.warnings:
        log.debug("discovery: %s", w)
    return d.info
