"""Payload shards: each processor layer's per-building content moved into one file per block.

A city's processor layer holds every fragment, plant and heap of every building. With shards
(``--shards block``), what belongs to building ``B`` moves to ``OUT_layers/<layer>/<block>.usdc``
(one file per block of :mod:`ruinkit.blocks`, the building at its own path there), and the
processor layer keeps an ``over B`` with a **payload** to it. A viewer opens the ruin unloaded
(``Usd.Stage.Open(path, load=Usd.Stage.LoadNone)``) and loads the buildings or blocks it looks
at (``stage.LoadAndUnload(block.buildings, [])``).

Payloads are weaker than everything in the layer stack and than the base's references
(LIVRPS), so only opinions that nothing weaker holds may move; the rest stays in the processor
layer, where it was, at the strength it had:

* a new prim (one neither the base nor a weaker processor layer has) moves with its type;
* a field of a prim (``active``, ``kind``, ``apiSchemas``...) moves unless the base or a
  weaker layer's local part authors that field on that prim (fracture's ``instanceable =
  false`` stays; its ``active = false`` on a broken part moves, so an unloaded building
  composes as the intact asset — though USD's traversal, and so a viewer, skips unloaded
  prims altogether);
* a property moves unless the base or a weaker layer's local part has it (moss's override of
  an authored material input stays); an ``xformOpOrder`` that stays keeps its prim's
  ``xformOp:*`` attributes with it (an op order naming an unloaded attribute is an error);
* composition arcs (references, payloads, inherits, specializes, variants) always stay;
* a relationship or connection whose targets leave the building stays (a payload cannot
  target outside its prim) and is **reported**: the layout rule is that a building's content
  points only inside the building.

Between processor layers the payloads keep their order: a stronger sublayer's payload comes
first in the composed list, so a later processor's moved opinion still beats an earlier one's.
Instanced buildings are left whole (a payload would change their prototype).

Shards are written field by field in sorted order, prims in the layer's own order, so the same
layer gives the same bytes; the composed result is that of the unsharded layer (tested per
prim, at every authored time).
"""

from __future__ import annotations

import posixpath
from dataclasses import dataclass, field
from typing import Sequence

from pxr import Sdf, Usd

from ruinkit.blocks import Blocks
from ruinkit.tokens import LAYER_DATA_KEY

SHARD_MODES = ("auto", "block", "none")
#: ``auto`` shards scenes with more buildings than this; smaller ones keep one file per layer.
AUTO_MIN_BUILDINGS = 24

_ARC_FIELDS = {"references", "payload", "inheritPaths", "specializes", "variantSetNames",
               "variantSelection"}
_LIST_OPS = ("explicitItems", "prependedItems", "appendedItems", "deletedItems", "orderedItems")


def resolve_mode(mode: str, n_buildings: int) -> str:
    if mode not in SHARD_MODES:
        from ruinkit.errors import RuinkitError

        raise RuinkitError(f"--shards must be one of {', '.join(SHARD_MODES)}, not {mode!r}")
    if mode == "auto":
        return "block" if n_buildings > AUTO_MIN_BUILDINGS else "none"
    return mode


@dataclass
class Split:
    """What :func:`split_layer` did to one layer."""

    shards: dict[str, Sdf.Layer] = field(default_factory=dict)  # block name -> shard layer
    leaks: list[str] = field(default_factory=list)  # "PROPERTY -> TARGET" kept local


class Held:
    """Which opinions are held by something weaker than a processor layer's payloads: the base
    scene (composed, references included) and the local part of the weaker processor layers."""

    def __init__(self, base: Usd.Stage):
        self.base = base
        self.weaker: list[Sdf.Layer] = []
        self._stacks: dict[Sdf.Path, list] = {}

    def _stack(self, path: Sdf.Path) -> list:
        stack = self._stacks.get(path)
        if stack is None:
            prim = self.base.GetPrimAtPath(path)
            stack = list(prim.GetPrimStack()) if prim else []
            self._stacks[path] = stack
        return stack

    def prim(self, path: Sdf.Path) -> bool:
        if self._stack(path):
            return True
        return any((s := lyr.GetPrimAtPath(path)) is not None and s.specifier != Sdf.SpecifierOver
                   for lyr in self.weaker)

    def field(self, path: Sdf.Path, key: str) -> bool:
        if any(s.HasInfo(key) for s in self._stack(path)):
            return True
        return any((s := lyr.GetPrimAtPath(path)) is not None and s.HasInfo(key) for lyr in self.weaker)

    def prop(self, path: Sdf.Path, name: str) -> bool:
        if any(s.layer.GetPropertyAtPath(s.path.AppendProperty(name)) for s in self._stack(path)):
            return True
        prop_path = path.AppendProperty(name)
        return any(lyr.GetPropertyAtPath(prop_path) for lyr in self.weaker)


def split_layer(layer: Sdf.Layer, held: Held, blocks: Blocks, buildings: Sequence[str], stage: Usd.Stage | None,
                new_shard, shard_asset) -> Split:
    """Move ``layer``'s per-building content into shards (in place: ``layer`` keeps the rest
    and gains one payload per building). ``new_shard(block_name)`` makes an empty shard layer;
    ``shard_asset(block_name)`` is the payload's asset path from ``layer``. Instanced buildings
    (on ``stage``) stay whole; ``stage=None``: the caller has left them out of ``buildings``."""
    out = Split()
    with Sdf.ChangeBlock():
        for b in buildings:
            path = Sdf.Path(b)
            spec = layer.GetPrimAtPath(path)
            blk = blocks.of(b)
            if spec is None or blk is None or (stage is not None and stage.GetPrimAtPath(path).IsInstance()):
                continue
            shard = out.shards.get(blk.name)
            if shard is None:
                shard = out.shards[blk.name] = new_shard(blk.name)
            asset = shard_asset(blk.name)
            _move(layer, spec, shard, path, held, out.leaks, posixpath.relpath(".", posixpath.dirname(asset) or "."))
            if shard.GetPrimAtPath(path) is not None:  # something moved
                spec = Sdf.CreatePrimInLayer(layer, path)
                spec.payloadList.Prepend(Sdf.Payload(asset, path))
        for name in [n for n, s in out.shards.items() if not s.rootPrims]:
            del out.shards[name]
    return out


def _move(layer: Sdf.Layer, spec: Sdf.PrimSpec, shard: Sdf.Layer, root: Sdf.Path, held: Held,
          leaks: list[str], up: str) -> None:
    """Move what may move of ``spec`` and its subtree into ``shard``; prune what is left empty.
    ``up``: the way from the shard's folder back to ``layer``'s (``..``)."""
    path = spec.path
    if spec.HasInfo("variantSetNames") or len(spec.variantSets):
        return  # variants stay whole where they are
    new = not held.prim(path)
    dst = None

    def target() -> Sdf.PrimSpec:
        nonlocal dst
        if dst is None:
            dst = Sdf.CreatePrimInLayer(shard, path)
        return dst

    if new and spec.specifier != Sdf.SpecifierOver:
        target().specifier = spec.specifier
        spec.specifier = Sdf.SpecifierOver
    if new and spec.HasInfo("typeName"):
        target().typeName = spec.typeName
        spec.ClearInfo("typeName")
    for key in sorted(spec.ListInfoKeys()):
        if key in _ARC_FIELDS or key in ("specifier", "typeName") or held.field(path, key):
            continue
        target().SetInfo(key, spec.GetInfo(key))
        spec.ClearInfo(key)
    # an op order that must stay (the base authors one) keeps the ops it names beside it, so an
    # unloaded building has no op order pointing at an attribute in an unloaded shard
    ops_stay = "xformOpOrder" in spec.properties and held.prop(path, "xformOpOrder")
    for prop in list(spec.properties):
        if held.prop(path, prop.name) or (ops_stay and prop.name.startswith("xformOp:")):
            continue
        outside = _targets_outside(prop, root)
        if outside:
            leaks.extend(f"{prop.path} -> {t}" for t in outside)
            continue
        _copy_property(prop, target(), layer, shard, up)
        spec.RemoveProperty(prop)
    for child in list(spec.nameChildren):
        _move(layer, child, shard, root, held, leaks, up)
        if _empty(child):
            del spec.nameChildren[child.name]


def _empty(spec: Sdf.PrimSpec) -> bool:
    return (spec.specifier == Sdf.SpecifierOver and not spec.properties and not spec.nameChildren
            and not [k for k in spec.ListInfoKeys() if k != "specifier"])


def _path_lists(prop: Sdf.PropertySpec):
    """The property's authored target or connection list (none for a plain attribute)."""
    if isinstance(prop, Sdf.RelationshipSpec):
        return [("targetPathList", prop.targetPathList)] if prop.HasInfo("targetPaths") else []
    return [("connectionPathList", prop.connectionPathList)] if prop.HasInfo("connectionPaths") else []


def _targets_outside(prop: Sdf.PropertySpec, root: Sdf.Path) -> list[str]:
    out = []
    for _, lst in _path_lists(prop):
        for op in _LIST_OPS:
            for p in getattr(lst, op):
                absolute = p.MakeAbsolutePath(prop.path.GetPrimPath())
                if not absolute.HasPrefix(root):
                    out.append(str(absolute))
    return out


def _reanchor(value, up: str):
    """An asset path (or array of them) relative to the processor layer, made relative to its
    shard, which lies in the folder ``up`` leads back from (``..``): a shard's
    ``moss_textures/x.png`` would otherwise resolve beside the shard, where there is none."""
    if up == ".":
        return value

    def one(a: Sdf.AssetPath) -> Sdf.AssetPath:
        p = a.path
        if not p or posixpath.isabs(p) or ":" in p.split("/")[0]:
            return a
        return Sdf.AssetPath(posixpath.normpath(posixpath.join(up, p)))

    if isinstance(value, Sdf.AssetPath):
        return one(value)
    if isinstance(value, Sdf.AssetPathArray):
        return Sdf.AssetPathArray([one(a) for a in value])
    return value


def _copy_property(src: Sdf.PropertySpec, prim: Sdf.PrimSpec, src_layer: Sdf.Layer, dst_layer: Sdf.Layer,
                   up: str) -> None:
    """Copy one property spec field by field, in sorted order (byte-identical output).

    The default goes through the typed setter: ``SetInfo("default", ...)`` stores a token as a
    string, which Python reads back the same but C++ readers (a shader's ``info:id``, a mesh's
    ``subdivisionScheme``) do not see at all. ``up``: see :func:`_reanchor`."""
    if isinstance(src, Sdf.RelationshipSpec):
        dst = Sdf.RelationshipSpec(prim, src.name, src.custom, src.variability)
        skip = {"custom", "variability", "targetPaths"}
    else:
        dst = Sdf.AttributeSpec(prim, src.name, src.typeName, src.variability, src.custom)
        skip = {"custom", "variability", "typeName", "timeSamples", "connectionPaths"}
    for key in sorted(src.ListInfoKeys()):
        if key == "default" and isinstance(src, Sdf.AttributeSpec):
            dst.default = _reanchor(src.default, up)
        elif key not in skip:
            dst.SetInfo(key, src.GetInfo(key))
    for attr_name, lst in _path_lists(src):
        out = getattr(dst, attr_name)
        if lst.isExplicit:
            out.explicitItems = list(lst.explicitItems)
        else:
            for op in ("prependedItems", "appendedItems", "deletedItems", "orderedItems"):
                items = list(getattr(lst, op))
                if items:
                    setattr(out, op, items)
    if isinstance(src, Sdf.AttributeSpec):
        for t in src_layer.ListTimeSamplesForPath(src.path):
            dst_layer.SetTimeSample(dst.path, t, _reanchor(src_layer.QueryTimeSample(src.path, t), up))


def split_block_layer(layer: Sdf.Layer, held: Held, buildings: Sequence[str], shard_record: dict,
                      shard_asset: str) -> tuple[Sdf.Layer, Sdf.Layer | None, list[str]]:
    """A block job's layer cut the other way round: ``(what stays, the block's shard or None,
    leaks)``, by the rules of :func:`split_layer`.

    A block job's layer holds its block's buildings and little else. Copying nearly all of it
    field by field into a new shard was a third of a fracture job; here the layer itself becomes
    the shard (its record becomes ``shard_record``) and only what must stay is copied out of it:
    site-level prims, composition arcs, opinions the base or a weaker layer holds, properties
    whose targets leave their building. ``shard_asset``: the payload's path from the layer."""
    stay = Sdf.Layer.CreateAnonymous("stay" + (posixpath.splitext(layer.identifier)[1] or ".usdc"))
    for key in layer.pseudoRoot.ListInfoKeys():
        stay.pseudoRoot.SetInfo(key, layer.pseudoRoot.GetInfo(key))
    mine = {Sdf.Path(b) for b in buildings}
    above = {p for b in mine for p in b.GetAncestorsRange() if p != b}
    up = posixpath.relpath(".", posixpath.dirname(shard_asset) or ".")
    leaks: list[str] = []
    kept: list[Sdf.Path] = []
    with Sdf.ChangeBlock():
        for spec in list(layer.rootPrims):
            _cut_block(layer, spec, stay, mine, above, held, leaks, up, kept)
        for path in kept:  # in the layer's order: the same bytes every run
            Sdf.CreatePrimInLayer(stay, path).payloadList.Prepend(Sdf.Payload(shard_asset, path))
        for key in layer.pseudoRoot.ListInfoKeys():
            if key not in _SHARD_LAYER_KEYS:
                layer.pseudoRoot.ClearInfo(key)
        data = dict(layer.customLayerData)
        data[LAYER_DATA_KEY] = shard_record
        layer.customLayerData = data
    return stay, (layer if kept else None), leaks


#: the layer metadata a shard keeps (:func:`ruinkit.layers.new_layer` writes these)
_SHARD_LAYER_KEYS = {"customLayerData", "timeCodesPerSecond", "framesPerSecond", "startTimeCode", "endTimeCode"}


def _cut_block(layer, spec, stay, mine, above, held, leaks, up, kept) -> None:
    path = spec.path
    if path in mine:
        _stay_out(layer, spec, stay, path, held, leaks, up)
        if _empty(spec):
            _remove(layer, spec)
        else:
            kept.append(path)
        return
    if path not in above:  # outside every building of the block: all of it stays
        _copy_subtree(layer, spec, stay)
        _remove(layer, spec)
        return
    # above a building: its own opinions stay, its children are sorted the same way
    _stay_fields(spec, stay, set(spec.ListInfoKeys()) - {"specifier"}, spec.specifier)
    for prop in list(spec.properties):
        _copy_property(prop, _stay_spec(stay, path), layer, stay, ".")
        spec.RemoveProperty(prop)
    for child in list(spec.nameChildren):
        _cut_block(layer, child, stay, mine, above, held, leaks, up, kept)
    spec.specifier = Sdf.SpecifierOver
    if _empty(spec):
        _remove(layer, spec)


def _stay_spec(stay: Sdf.Layer, path: Sdf.Path) -> Sdf.PrimSpec:
    return stay.GetPrimAtPath(path) or Sdf.CreatePrimInLayer(stay, path)


def _stay_fields(spec, stay, keys, specifier) -> None:
    """Move the prim fields ``keys`` (and a specifier other than over) into ``stay``."""
    if not keys and specifier == Sdf.SpecifierOver:
        return
    dst = _stay_spec(stay, spec.path)
    if specifier != Sdf.SpecifierOver:
        dst.specifier = specifier
    for key in sorted(keys):
        dst.SetInfo(key, spec.GetInfo(key))
        spec.ClearInfo(key)


def _stay_out(layer, spec, stay, root, held, leaks, up) -> None:
    """Within a building: move what may not go into the payload out of ``spec``'s subtree."""
    path = spec.path
    if spec.HasInfo("variantSetNames") or len(spec.variantSets):
        _copy_subtree(layer, spec, stay)  # variants stay whole where they are
        for key in [k for k in spec.ListInfoKeys() if k != "specifier"]:
            spec.ClearInfo(key)
        spec.specifier = Sdf.SpecifierOver
        for prop in list(spec.properties):
            spec.RemoveProperty(prop)
        for child in list(spec.nameChildren):
            del spec.nameChildren[child.name]
        return
    new = not held.prim(path)
    keys = {k for k in spec.ListInfoKeys() if k != "specifier"
            and (k in _ARC_FIELDS or (not new and k == "typeName") or (k != "typeName" and held.field(path, k)))}
    _stay_fields(spec, stay, keys, spec.specifier if not new else Sdf.SpecifierOver)
    if not new:
        spec.specifier = Sdf.SpecifierOver
    ops_stay = "xformOpOrder" in spec.properties and held.prop(path, "xformOpOrder")
    for prop in list(spec.properties):
        outside = []
        if not (held.prop(path, prop.name) or (ops_stay and prop.name.startswith("xformOp:"))):
            outside = _targets_outside(prop, root)
            if not outside:
                _reanchor_in_place(layer, prop, up)
                continue
            leaks.extend(f"{prop.path} -> {t}" for t in outside)
        _copy_property(prop, _stay_spec(stay, path), layer, stay, ".")
        spec.RemoveProperty(prop)
    for child in list(spec.nameChildren):
        _stay_out(layer, child, stay, root, held, leaks, up)
        if _empty(child):
            del spec.nameChildren[child.name]


def _reanchor_in_place(layer: Sdf.Layer, prop: Sdf.PropertySpec, up: str) -> None:
    """An asset-valued attribute left in the layer that becomes a shard one folder down."""
    if not isinstance(prop, Sdf.AttributeSpec) or prop.typeName not in (Sdf.ValueTypeNames.Asset,
                                                                         Sdf.ValueTypeNames.AssetArray):
        return
    if prop.HasInfo("default"):
        prop.default = _reanchor(prop.default, up)
    for t in layer.ListTimeSamplesForPath(prop.path):
        layer.SetTimeSample(prop.path, t, _reanchor(layer.QueryTimeSample(prop.path, t), up))


def _copy_subtree(src: Sdf.Layer, spec: Sdf.PrimSpec, dst: Sdf.Layer) -> None:
    """``spec`` and everything under it into ``dst``, field by field in sorted order."""
    out = _stay_spec(dst, spec.path)
    if spec.specifier != Sdf.SpecifierOver:
        out.specifier = spec.specifier
    for key in sorted(spec.ListInfoKeys()):
        if key != "specifier":
            out.SetInfo(key, spec.GetInfo(key))
    for prop in spec.properties:
        _copy_property(prop, out, src, dst, ".")
    for variant_set in spec.variantSets:
        for variant in variant_set.variants:
            Sdf.CopySpec(src, variant.primSpec.path, dst, variant.primSpec.path)  # rare: variants of our own
    for child in spec.nameChildren:
        _copy_subtree(src, child, dst)


def _remove(layer: Sdf.Layer, spec: Sdf.PrimSpec) -> None:
    parent = spec.nameParent
    if parent is not None and parent != layer.pseudoRoot:
        del parent.nameChildren[spec.name]
    else:
        del layer.rootPrims[spec.name]
