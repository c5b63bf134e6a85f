"""``kind`` and ``assetInfo`` on the prims ruinkit creates, so pipelines can tell what is ours.

A processor defines new prims (fragments, ivy plants, rubble, vegetation, materials) beside
or under the base's. Each *root* of such a new subtree (a prim defined only by this
processor's layers whose parent exists without them) gets, in the processor's layer:

* ``assetInfo``: ``name`` (the prim's name), ``version`` (ruinkit's version) and
  ``ruinkit = {processor, processorVersion}``: which tool and step made it;
* ``kind`` consistent with the model hierarchy (what USD's and NVIDIA's KindChecker accept):
  ``subcomponent`` inside a component (a building's fragments, its ivy), ``group`` for a
  Scope or Xform directly under a group model (site-level vegetation under an assembly), and
  no kind anywhere else (a model may only sit under group models).
"""

from __future__ import annotations

from typing import Iterable

from pxr import Kind, Sdf, Usd, UsdGeom

import ruinkit


def mark_new_prims(stage: Usd.Stage, layers: Iterable[Sdf.Layer], processor: str,
                   processor_version: str) -> list[str]:
    """Author kind and assetInfo on the roots of the prims ``layers`` (one processor's) define
    and nothing else does; return those roots' paths."""
    layers = list(layers)
    ours = {lyr.identifier for lyr in layers}
    marked: list[str] = []
    for layer in layers:
        for spec in _new_roots(stage, layer, ours):
            info = {"name": spec.name, "version": ruinkit.__version__,
                    "ruinkit": {"processor": processor, "processorVersion": str(processor_version)}}
            if not spec.HasInfo("assetInfo"):
                spec.SetInfo("assetInfo", info)
            kind = _kind_for(stage, spec.path)
            if kind and not spec.HasInfo("kind"):
                spec.SetInfo("kind", kind)
            marked.append(str(spec.path))
    return marked


def _new_roots(stage: Usd.Stage, layer: Sdf.Layer, ours: set[str]) -> list[Sdf.PrimSpec]:
    roots: list[Sdf.PrimSpec] = []
    stack = list(reversed(layer.rootPrims))
    while stack:
        spec = stack.pop()
        if _only_ours(stage, spec.path, ours):
            if spec.specifier == Sdf.SpecifierDef and not _only_ours(stage, spec.path.GetParentPath(), ours):
                roots.append(spec)
            continue  # everything below a new prim is new too
        stack.extend(reversed(spec.nameChildren))
    return roots


def _only_ours(stage: Usd.Stage, path: Sdf.Path, ours: set[str]) -> bool:
    prim = stage.GetPrimAtPath(path)
    if not prim or prim.IsPseudoRoot():
        return False
    return all(s.layer.identifier in ours for s in prim.GetPrimStack())


def _kind_for(stage: Usd.Stage, path: Sdf.Path) -> str | None:
    parent = stage.GetPrimAtPath(path.GetParentPath())
    p = parent
    while p and not p.IsPseudoRoot():
        k = Usd.ModelAPI(p).GetKind()
        if k and Kind.Registry.IsA(k, Kind.Tokens.component):
            return Kind.Tokens.subcomponent
        p = p.GetParent()
    prim = stage.GetPrimAtPath(path)
    if parent and Usd.ModelAPI(parent).IsGroup() and (prim.IsA(UsdGeom.Xform) or prim.IsA(UsdGeom.Scope)):
        return Kind.Tokens.group
    return None
