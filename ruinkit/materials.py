"""What a part is made of, read once for every processor (fracture's break pattern, collapse's decay).

Two levels, because the processors need different detail:

* the **structural class** (timber, masonry, concrete, metal, glass): how long a part lasts
  and how it carries load (collapse's decay rates);
* the **surface class** (brick, stone, plaster, concrete, wood, metal, glass): how it breaks
  and what its cut faces look like (fracture's patterns and interior materials). Each surface
  class belongs to one structural class (:data:`STRUCTURAL`).

A part's class comes from, strongest first: the per-prim override ``ruin:destructible:material``
(surface or structural class), ``ruin:decay:material`` (structural class), words of its bound
material's name, words of its own name. Authored values are read on the prim or its nearest
ancestor that has one, so a whole building can be tagged once.
"""

from __future__ import annotations

from pxr import UsdShade

#: structural classes (collapse's decay rates are per class)
MATERIALS = ("timber", "masonry", "concrete", "metal", "glass")

#: surface classes, each with the words of a material or prim name that say it; the first
#: class with a matching word wins (so "WindowFrameWood" is glass: glass words come first)
SURFACE_WORDS = (
    ("glass", ("glass", "pane", "window")),
    ("wood", ("wood", "timber", "plank", "log", "shingle", "thatch")),
    ("concrete", ("concrete", "cement")),
    ("metal", ("metal", "steel", "iron", "zinc", "tin")),
    ("brick", ("brick", "tile")),
    ("plaster", ("plaster", "stucco")),
    ("stone", ("stone", "rock", "masonry")),
)
SURFACES = tuple(c for c, _ in SURFACE_WORDS)

#: the structural class of each surface class
STRUCTURAL = {"glass": "glass", "wood": "timber", "concrete": "concrete", "metal": "metal",
              "brick": "masonry", "plaster": "masonry", "stone": "masonry"}
#: a structural class named where a surface class is wanted
SURFACE_OF = {"timber": "wood", "masonry": "brick", "concrete": "concrete", "metal": "metal", "glass": "glass"}

OVERRIDE = "ruin:destructible:material"
DECAY_OVERRIDE = "ruin:decay:material"


def surface_class(name: str | None) -> str | None:
    """Surface class from words of a material's (or prim's) name; None when no word matches."""
    if not name:
        return None
    low = name.lower()
    for cls, words in SURFACE_WORDS:
        if any(w in low for w in words):
            return cls
    return None


def material_class(name: str | None) -> str | None:
    """Structural class from words of a material's (or prim's) name; None when no word matches."""
    s = surface_class(name)
    return STRUCTURAL[s] if s else None


def _authored(prim, name: str):
    """The value of ``name`` on ``prim`` or its nearest ancestor that authors it."""
    p = prim
    while p and not p.IsPseudoRoot():
        a = p.GetAttribute(name)
        if a and a.HasAuthoredValue():
            return a.Get()
        p = p.GetParent()
    return None


def _bound_name(prim) -> str | None:
    mat = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()[0]
    return mat.GetPrim().GetName() if mat else None


def prim_surface_class(prim) -> str | None:
    """Surface class of a part (see the module docstring); None when nothing says.

    Raises ValueError for an override that names no class.
    """
    if not prim:
        return None
    value = _authored(prim, OVERRIDE)
    if value:
        v = str(value)
        if v in SURFACES:
            return v
        if v in SURFACE_OF:
            return _refine(prim, SURFACE_OF[v])
        raise ValueError(f"{prim.GetPath()}: {OVERRIDE} must be one of {', '.join(SURFACES + MATERIALS)}, "
                         f"not {v!r}")
    value = _authored(prim, DECAY_OVERRIDE)
    if value and str(value) in SURFACE_OF:
        return _refine(prim, SURFACE_OF[str(value)])
    return surface_class(_bound_name(prim)) or surface_class(prim.GetName())


def _refine(prim, default: str) -> str:
    """A structural override made finer by the names where they agree (masonry named Plaster)."""
    named = surface_class(_bound_name(prim)) or surface_class(prim.GetName())
    return named if named and STRUCTURAL[named] == STRUCTURAL[default] else default
