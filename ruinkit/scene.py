"""Scene discovery: which prims are buildings and their parts, the ground, trees and props.

Authored schema wins (``RuinRoleAPI``'s ``ruin:role``, inherited from the nearest ancestor;
``RuinDestructibleAPI`` marks a building; ``RuinGrowthAPI`` a tree). Elsewhere the documented
heuristics below decide; ``ruinkit apply --dry-run`` shows the result.

Heuristics, in order:

1. Prims under a role of ``ignore``, and guides, cameras and lights, are skipped.
2. A **building** is the outermost prim that has ``RuinDestructibleAPI`` or role ``building``;
   else a model or Xform (not of kind ``group``) whose name has a building word (building,
   house, tower, block, apartment, garage, shop, church, hall, facade, ruin, barn, office,
   hotel, school, factory, warehouse), singular, or a compound ending in one ("Townhouse"),
   and which holds meshes. Names are split into words ("WallSouth_F0" -> wall, south, f), so
   "Street" is no tree and "Buildings" (a group of them) no building.
3. A building's **parts** are its Mesh prims; each part's role comes from its own or its
   ancestors' names (wall, floor/slab, roof, door, window, glass/pane, column/pillar,
   stair), else ``part``. Doors, windows and glass are ``small``; the rest ``large``, except
   parts under 1.5 m across, which count as small.
4. **Trees**: an Xformable (not a ``group``) named with the word tree, pine, oak,
   birch, palm, bush or shrub, or with RuinGrowthAPI.
5. **Ground**: names with the word ground, terrain, landscape, street, road or pavement; failing
   that, the large, flat, lowest mesh (horizontal extent over 10x its height, lowest top).
6. Everything else with meshes is a **prop** (its outermost model, or the mesh itself).
"""

from __future__ import annotations

import fnmatch
import re
from dataclasses import dataclass, field

import numpy as np
from pxr import Usd, UsdGeom

from ruinkit import tokens
from ruinkit.params import nearest_authored

BUILDING_WORDS = ("building", "house", "tower", "block", "apartment", "garage", "shop", "church",
                  "hall", "facade", "ruin", "barn", "office", "hotel", "school", "factory", "warehouse")
TREE_WORDS = ("tree", "pine", "oak", "birch", "palm", "bush", "shrub")
GROUND_WORDS = ("ground", "terrain", "landscape", "street", "road", "pavement")
PART_WORDS = (
    ("window", ("window",)),
    ("glass", ("glass", "pane")),
    ("door", ("door", "gate")),
    ("roof", ("roof", "gable")),
    ("floor", ("floor", "slab", "ceiling")),
    ("column", ("column", "pillar")),
    ("stairs", ("stair", "step")),
    ("wall", ("wall", "facade", "chimney")),
)
SMALL_SIZE_M = 1.5


@dataclass
class Part:
    path: str
    role: str
    category: str  # "small" or "large"


@dataclass
class Building:
    path: str
    parts: list[Part] = field(default_factory=list)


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

    @property
    def up_index(self) -> int:
        return 2 if self.up_axis == "Z" else 1

    def building_of(self, path: str) -> Building | None:
        for b in self.buildings:
            if path == b.path or path.startswith(b.path + "/"):
                return b
        return None

    def summary_lines(self) -> list[str]:
        lines = [f"up axis {self.up_axis}, {self.meters_per_unit:g} m per unit"]
        for b in self.buildings:
            roles = {}
            for p in b.parts:
                roles[p.role] = roles.get(p.role, 0) + 1
            desc = ", ".join(f"{n} {r}" for r, n in sorted(roles.items()))
            lines.append(f"building {b.path}: {len(b.parts)} part(s) ({desc})")
        for label, items in (("ground", self.ground), ("tree", self.trees),
                             ("vegetation", self.vegetation), ("prop", self.props)):
            for path in items:
                lines.append(f"{label} {path}")
        for path, why in self.skipped:
            lines.append(f"skipped {path}: {why}")
        return lines


def name_tokens(name: str) -> list[str]:
    """Lower-case words of a prim name: ``"WallSouth_F0"`` -> ``["wall", "south", "f"]``."""
    spaced = re.sub(r"([a-z])([A-Z])", r"\1 \2", name)
    return re.findall(r"[a-z]+", spaced.lower())


def _word_match(name: str, words, plural: bool = True, compound: bool = False) -> bool:
    """Whether a whole word of ``name`` is one of ``words`` (or its plural, or, with
    ``compound``, a compound ending in it: "townhouse"). "Street" does not match "tree"."""
    for token in name_tokens(name):
        for w in words:
            if token == w or (plural and token in (w + "s", w + "es")):
                return True
            if compound and token.endswith(w) and len(token) >= len(w) + 3:
                return True
    return False


def _has_word(name: str, words) -> bool:
    return _word_match(name, words)


def authored_role(prim: Usd.Prim) -> str | None:
    """The nearest authored ``ruin:role`` on the prim or its ancestors (``auto`` is not a role)."""
    value, _ = nearest_authored(prim, tokens.ROLE, skip=("auto",))
    return None if value is None else str(value)


def part_role(prim: Usd.Prim, building_path: str) -> str:
    role = authored_role(prim)
    if role in tokens.PART_ROLES:
        return role
    p = prim
    while p and str(p.GetPath()) != building_path and not p.IsPseudoRoot():
        for r, words in PART_WORDS:
            if _has_word(p.GetName(), words):
                return r
        mat = _material_name(p)
        if mat and _has_word(mat, ("glass",)):
            return "glass"
        p = p.GetParent()
    return "part"


def _material_name(prim: Usd.Prim) -> str | None:
    rel = prim.GetRelationship("material:binding")
    if rel:
        targets = rel.GetTargets()
        if targets:
            return targets[0].name
    return None


def _category(prim: Usd.Prim, role: str, cache: UsdGeom.BBoxCache) -> str:
    value, _ = nearest_authored(prim, "ruin:destructible:category", skip=("auto",))
    if value is not None:
        return str(value)
    if role in tokens.SMALL_ROLES:
        return "small"
    if role in ("wall", "floor", "roof"):
        return "large"
    size = _diagonal(prim, cache)
    return "small" if size < SMALL_SIZE_M else "large"


def _diagonal(prim: Usd.Prim, cache: UsdGeom.BBoxCache) -> float:
    r = cache.ComputeWorldBound(prim).ComputeAlignedRange()
    if r.IsEmpty():
        return 0.0
    return float(np.linalg.norm(np.array(r.GetMax()) - np.array(r.GetMin())))


def _is_building(prim: Usd.Prim) -> bool:
    role = authored_role(prim)
    if role is not None:
        return role == "building" and (not prim.GetParent() or authored_role(prim.GetParent()) != "building")
    if prim.HasAPI(tokens.DESTRUCTIBLE_API):
        return True
    if not prim.IsA(UsdGeom.Xform) and not Usd.ModelAPI(prim).IsModel():
        return False
    if Usd.ModelAPI(prim).GetKind() == "group":
        return False  # a group of buildings ("Buildings") is not one
    return _word_match(prim.GetName(), BUILDING_WORDS, plural=False, compound=True)


def _skip(prim: Usd.Prim) -> bool:
    if prim.IsA(UsdGeom.Camera) or prim.GetTypeName().endswith("Light"):
        return True
    img = UsdGeom.Imageable(prim)
    if img and img.GetPurposeAttr().Get() == UsdGeom.Tokens.guide:
        return True
    return authored_role(prim) == "ignore"


def _meshes_under(prim: Usd.Prim) -> list[Usd.Prim]:
    it = iter(Usd.PrimRange(prim, Usd.TraverseInstanceProxies()))
    out = []
    for p in it:
        if _skip(p):
            it.PruneChildren()
            continue
        if p.IsA(UsdGeom.Mesh):
            out.append(p)
    return out


def visible_meshes(root: Usd.Prim) -> list[Usd.Prim]:
    """Mesh prims under ``root`` (itself included) that stand in the scene: not guides or
    proxies, and not the prototypes of a PointInstancer (they are only placed by it)."""
    out = []
    it = iter(Usd.PrimRange(root))
    for p in it:
        img = UsdGeom.Imageable(p)
        if img and img.GetPurposeAttr().Get() in (UsdGeom.Tokens.guide, UsdGeom.Tokens.proxy):
            it.PruneChildren()
            continue
        if p.IsA(UsdGeom.PointInstancer):
            it.PruneChildren()
            continue
        if p.IsA(UsdGeom.Mesh):
            out.append(p)
    return out


def _matches(path: str, patterns) -> bool:
    return any(fnmatch.fnmatchcase(path, pat) or fnmatch.fnmatchcase(path, pat.rstrip("/") + "/*")
               for pat in patterns)


def discover(stage: Usd.Stage, include=(), exclude=()) -> SceneInfo:
    """Classify the stage's prims (see the module docstring for the rules).

    ``include``/``exclude`` are prim-path patterns (fnmatch, ``/Town/House_*``) selecting which
    buildings take part; excluded buildings become props.
    """
    info = SceneInfo(up_axis=str(UsdGeom.GetStageUpAxis(stage)),
                     meters_per_unit=float(UsdGeom.GetStageMetersPerUnit(stage)))
    cache = UsdGeom.BBoxCache(Usd.TimeCode.Default(), [UsdGeom.Tokens.default_, UsdGeom.Tokens.render])
    candidates_ground: list[Usd.Prim] = []
    it = iter(Usd.PrimRange(stage.GetPseudoRoot(), Usd.TraverseInstanceProxies()))
    next(it)  # pseudo-root
    for prim in it:
        if _skip(prim):
            it.PruneChildren()
            continue
        path = str(prim.GetPath())
        role = authored_role(prim)
        if _is_building(prim):
            meshes = _meshes_under(prim)
            it.PruneChildren()
            if not meshes:
                info.skipped.append((path, "building without meshes"))
                continue
            if (include and not _matches(path, include)) or _matches(path, exclude):
                info.props.append(path)
                continue
            b = Building(path)
            for m in meshes:
                r = part_role(m, path)
                b.parts.append(Part(str(m.GetPath()), r, _category(m, r, cache)))
            info.buildings.append(b)
            continue
        if role == "tree" or prim.HasAPI(tokens.GROWTH_API) or (role is None and _word_match(prim.GetName(), TREE_WORDS)
                                                                  and prim.IsA(UsdGeom.Xformable)
                                                                  and Usd.ModelAPI(prim).GetKind() != "group"):
            if _meshes_under(prim) or prim.IsA(UsdGeom.Gprim):
                (info.vegetation if role == "vegetation" else info.trees).append(path)
                it.PruneChildren()
                continue
        if role == "vegetation":
            info.vegetation.append(path)
            it.PruneChildren()
            continue
        if role == "ground" or (role is None and _has_word(prim.GetName(), GROUND_WORDS)):
            if _meshes_under(prim):
                info.ground.append(path)
                it.PruneChildren()
                continue
        if role == "prop":
            info.props.append(path)
            it.PruneChildren()
            continue
        if prim.IsA(UsdGeom.Mesh):
            candidates_ground.append(prim)
    if not info.ground and candidates_ground:
        ground = _flat_lowest(candidates_ground, cache)
        if ground is not None:
            info.ground.append(str(ground.GetPath()))
            candidates_ground.remove(ground)
    info.props.extend(_prop_roots(candidates_ground))
    for lst in (info.ground, info.trees, info.vegetation, info.props):
        lst.sort()
    info.buildings.sort(key=lambda b: b.path)
    return info


def _flat_lowest(meshes, cache) -> Usd.Prim | None:
    best, best_key = None, None
    up = 2 if UsdGeom.GetStageUpAxis(meshes[0].GetStage()) == "Z" else 1
    for m in meshes:
        r = cache.ComputeWorldBound(m).ComputeAlignedRange()
        if r.IsEmpty():
            continue
        lo, hi = np.array(r.GetMin()), np.array(r.GetMax())
        ext = hi - lo
        horiz = [ext[i] for i in range(3) if i != up]
        if min(horiz) <= 0 or ext[up] * 10 > min(horiz):
            continue
        key = (hi[up], -horiz[0] * horiz[1])
        if best_key is None or key < best_key:
            best, best_key = m, key
    return best


def _prop_roots(meshes) -> list[str]:
    """The outermost model (kind) above each leftover mesh, else the mesh itself."""
    roots = set()
    for m in meshes:
        root = m
        p = m.GetParent()
        while p and not p.IsPseudoRoot():
            if Usd.ModelAPI(p).GetKind() in ("component", "subcomponent") :
                root = p
            p = p.GetParent()
        roots.add(str(root.GetPath()))
    return sorted(roots)
