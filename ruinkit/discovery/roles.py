"""The role of each part of a building: from its authored ``ruin:role``, else its name or its
ancestors' names, else its material (name, then opacity), else its geometry.

Geometry, relative to the building it belongs to (height H from its base):

- panels: a part whose area is nearly all vertical and whose connected pieces are each thin
  (under 0.3 m) is a **door** when a piece reaches down to the base, else a **window**;
- **roof**: a part facing up over a third of its area that reaches the building's top, or that
  starts above the lower fifth and is mostly sloped, or faces up over half its area above the
  lower sixth (a porch roof);
- **floor**: a thin horizontal part (up- and down-facing area, under 0.1 H or 0.5 m thick);
- **wall**: a mostly vertical part over a quarter of the height (or 5 % of the area), or one that stands from the base over most of the height;
- anything else is a ``part``.
"""

from __future__ import annotations

import numpy as np
from pxr import Usd, UsdShade

from ruinkit.discovery.geometry import Geom, MeshData
from ruinkit.discovery.words import part_word

PANEL_THICKNESS_M = 0.3
PANEL_MAX_SIZE_M = 3.5  # a door or window piece is no larger


class Materials:
    """The bound material of a prim: its name and its surface's constant opacity (cached)."""

    def __init__(self):
        self._info: dict = {}
        self._bound: dict = {}

    def prefetch(self, prims) -> None:
        """Resolve the bindings of many prims in one call (much faster than one by one)."""
        prims = [p for p in prims if p.GetPath() not in self._bound]
        if not prims:
            return
        try:
            mats, _ = UsdShade.MaterialBindingAPI.ComputeBoundMaterials(prims)
        except Exception:
            return
        for p, m in zip(prims, mats):
            self._bound[p.GetPath()] = m

    def of(self, prim: Usd.Prim) -> tuple[str | None, float]:
        mat = self._bound.get(prim.GetPath())
        if mat is None:
            try:
                mat, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
            except Exception:
                return None, 1.0
        if not mat:
            return None, 1.0
        path = mat.GetPath()
        if path not in self._info:
            self._info[path] = (path.name, _opacity(mat))
        return self._info[path]


def _opacity(mat: UsdShade.Material) -> float:
    try:
        shader = mat.ComputeSurfaceSource()[0]
    except Exception:
        return 1.0
    if not shader:
        return 1.0
    inp = shader.GetInput("opacity")
    if not inp or inp.HasConnectedSource():
        return 1.0
    v = inp.Get()
    try:
        return float(v) if v is not None else 1.0
    except (TypeError, ValueError):
        return 1.0


def from_names(prim: Usd.Prim, building_path: str) -> tuple[str, str] | None:
    p = prim
    while p and str(p.GetPath()) != building_path and not p.IsPseudoRoot():
        role = part_word(p.GetName())
        if role:
            return role, f"name {p.GetName()!r}"
        p = p.GetParent()
    return None


def from_material(name: str | None, opacity: float) -> tuple[str, str] | None:
    role = part_word(name or "")
    if role:
        return role, f"material {name!r}"
    if opacity < 0.95:
        return "glass", f"material {name!r} is {1 - opacity:.0%} transparent"
    return None


def _thin_pieces(md: MeshData, up: int, mpu: float) -> tuple[float, float] | None:
    """(share of the area in thin, door-or-window-sized pieces, lowest bottom of them) or None."""
    h = [i for i in range(3) if i != up]
    if len(md.piece_area) == 1:  # one piece: its bounds are the mesh's
        e = md.geom.size * mpu
        if min(e[h[0]], e[h[1]]) <= PANEL_THICKNESS_M and max(e) <= PANEL_MAX_SIZE_M:
            return 1.0, float(md.geom.lo[up])
        return None
    ext = (md.piece_hi - md.piece_lo) * mpu
    thin = (np.min(ext[:, h], axis=1) <= PANEL_THICKNESS_M) & (ext.max(axis=1) <= PANEL_MAX_SIZE_M)
    total = md.piece_area.sum()
    if total <= 0 or not thin.any():
        return None
    return float(md.piece_area[thin].sum() / total), float(md.piece_lo[thin, up].min())


def from_geometry(md: MeshData | None, b: Geom, up: int, mpu: float) -> tuple[str, str]:
    if md is None or md.geom.area <= 0:
        return "part", "no readable geometry"
    g = md.geom
    H = max(b.size[up], 1e-12)
    rel_lo = (g.lo[up] - b.lo[up]) / H
    rel_hi = (g.hi[up] - b.lo[up]) / H
    vert = g.a_vert / g.area
    horiz = (g.a_up + g.a_down) / g.area
    cap = float(g.cap_a.sum()) / g.area
    if vert >= 0.7 and g.area <= 0.15 * b.area:
        thin = _thin_pieces(md, up, mpu)
        if thin is not None and thin[0] >= 0.8:
            bottom = (thin[1] - b.lo[up]) / H
            if bottom <= 0.1 or (thin[1] - b.lo[up]) * mpu <= 0.4:
                return "door", "thin vertical panels at the base"
            return "window", f"thin vertical panels {bottom:.0%} up the building"
    thickness = g.size[up]
    if horiz >= 0.7 and (thickness <= 0.1 * H or thickness * mpu <= 0.5) and rel_hi < 0.9:
        return "floor", f"thin horizontal slab at {rel_lo:.0%} of the height"
    if cap >= 0.33 and rel_hi >= 0.85 and rel_lo >= 0.2:
        return "roof", "faces up, caps the building"
    if cap >= 0.33 and rel_lo >= 0.2 and g.a_up < 0.5 * float(g.cap_a.sum()):
        return "roof", "sloped, above the ground floor"
    if g.a_up >= 0.5 * g.area and rel_lo >= 0.15:
        return "roof", "faces up, above the ground floor"
    if vert >= 0.5 and (rel_hi - rel_lo >= 0.25 or g.area >= 0.05 * b.area):
        return "wall", f"{vert:.0%} vertical"
    if rel_lo <= 0.1 and rel_hi - rel_lo >= 0.6:
        return "wall", f"stands from the base over {rel_hi - rel_lo:.0%} of the height"
    return "part", "no role fits its shape"
