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


def from_geometry(md: MeshData | None, b: Geom, up: int, mpu: float) -> tuple[str, str]:
    """The role of one part from its shape relative to its building (see the module docstring)."""
    return from_geometry_many([md], [b], up, mpu)[0]


def from_geometry_many(mds, bgeoms, up: int, mpu: float) -> list[tuple[str, str]]:
    """``from_geometry`` for many parts at once, each with its building's summary: the rules are
    evaluated as arrays (a city has tens of thousands of parts)."""
    n = len(mds)
    out: list = [("part", "no readable geometry")] * n
    ok = [i for i, md in enumerate(mds) if md is not None and md.geom.area > 0]
    if not ok:
        return out
    g_rows = [(md.geom.area, md.geom.a_vert, md.geom.a_up, md.geom.a_down, md.geom.cap_sum, md.geom.lo[up],
               md.geom.hi[up], md.thin_share, md.thin_bottom) for md in (mds[i] for i in ok)]
    b_rows = [(b.lo[up], b.size[up], b.area) for b in (bgeoms[i] for i in ok)]
    area, a_vert, a_up, a_down, cap_sum, lo, hi, thin_share, thin_bottom = np.array(g_rows, dtype=np.float64).T
    b_lo, b_h, b_area = np.array(b_rows, dtype=np.float64).T
    H = np.maximum(b_h, 1e-12)
    rel_lo, rel_hi = (lo - b_lo) / H, (hi - b_lo) / H
    vert, horiz, cap = a_vert / area, (a_up + a_down) / area, cap_sum / area
    thickness = hi - lo
    panel = (vert >= 0.7) & (area <= 0.15 * b_area) & (thin_share >= 0.8)  # thin_share is -1 without thin pieces
    bottom = (thin_bottom - b_lo) / H
    door = panel & ((bottom <= 0.1) | ((thin_bottom - b_lo) * mpu <= 0.4))
    rules = np.stack([
        door,
        panel & ~door,
        (horiz >= 0.7) & ((thickness <= 0.1 * H) | (thickness * mpu <= 0.5)) & (rel_hi < 0.9),
        (cap >= 0.33) & (rel_hi >= 0.85) & (rel_lo >= 0.2),
        (cap >= 0.33) & (rel_lo >= 0.2) & (a_up < 0.5 * cap_sum),
        (a_up >= 0.5 * area) & (rel_lo >= 0.15),
        (vert >= 0.5) & ((rel_hi - rel_lo >= 0.25) | (area >= 0.05 * b_area)),
        (rel_lo <= 0.1) & (rel_hi - rel_lo >= 0.6),
        np.ones(len(ok), bool),
    ])
    first = rules.argmax(axis=0).tolist()
    for j, (i, r) in enumerate(zip(ok, first)):
        if r == 0:
            out[i] = ("door", "thin vertical panels at the base")
        elif r == 1:
            out[i] = ("window", f"thin vertical panels {bottom[j]:.0%} up the building")
        elif r == 2:
            out[i] = ("floor", f"thin horizontal slab at {rel_lo[j]:.0%} of the height")
        elif r == 3:
            out[i] = ("roof", "faces up, caps the building")
        elif r == 4:
            out[i] = ("roof", "sloped, above the ground floor")
        elif r == 5:
            out[i] = ("roof", "faces up, above the ground floor")
        elif r == 6:
            out[i] = ("wall", f"{vert[j]:.0%} vertical")
        elif r == 7:
            out[i] = ("wall", f"stands from the base over {rel_hi[j] - rel_lo[j]:.0%} of the height")
        else:
            out[i] = ("part", "no role fits its shape")
    return out
