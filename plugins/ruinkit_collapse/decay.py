"""Structural ageing: the year each fragment of an abandoned building gives way.

A ruin of 50 years reads like photographs of abandoned towns when the structure fails in the
order real buildings do: once water gets in (the building's onset), timber roofs rot and fall
in first, then the timber floors, top storey first, each onto the one below; walls, open to
the weather, crumble from the top down, faster in the middle of a span than at the corners
(which brace each other), leaving jagged, stepped outlines; concrete outlasts brick and
plaster, which outlast timber. What a failing part carried comes down with it: that is the
support graph's job (graph.py), not this module's.

Every rate is per **part class** (roof, floor, wall, other large parts) and **material
class** (timber, masonry, concrete, metal, glass) in :data:`LIFE` and :data:`CRUMBLE`
(documented in docs/collapse.md), scaled per building by a durability drawn from the seed
(the variety of a real town: some houses are shells after 20 years, some blocks still stand)
and per prim by ``ruin:decay:rate`` (a multiplier of the decay speed; 0 never decays) and
``ruin:decay:material`` (the material class, when the bound material's name does not say).

Material class of a part: ``ruin:decay:material`` when authored, else words of its bound
material's name (wood/timber/plank -> timber; brick/stone/plaster/stucco/tile -> masonry;
concrete/cement -> concrete; metal/steel/iron -> metal; glass -> glass), else masonry.
Roofs and floors of a building whose walls are not concrete are carried by timber (joists,
rafters: tiles and screeds sit on wood), whatever their surface material says.

No USD here: :func:`failure_years` takes plain arrays.
"""

from __future__ import annotations

import numpy as np

from ruinkit.materials import MATERIALS, material_class  # noqa: F401  (one classification, shared with fracture)

#: (median, spread) years after the building's onset at which a roof or floor gives way,
#: per material class; the top floor goes first, each storey below ``storeyYears`` later.
LIFE = {
    "roof": {"timber": (7.0, 4.0), "masonry": (9.0, 4.0), "concrete": (26.0, 8.0), "metal": (14.0, 5.0),
             "glass": (2.0, 1.0)},
    "floor": {"timber": (11.0, 4.0), "masonry": (13.0, 4.0), "concrete": (30.0, 8.0), "metal": (18.0, 5.0),
              "glass": (3.0, 1.0)},
}
STOREY_YEARS = 3.0

#: metres of wall height lost per decade once the wall tops are open (after the roof fails).
CRUMBLE = {"timber": 3.0, "masonry": 1.6, "concrete": 0.6, "metal": 1.0, "glass": 4.0}
#: years the corners of a building outlast the middle of its spans (within CORNER_M metres)
CORNER_YEARS = 8.0
CORNER_M = 3.0
#: ... or within this share of the building's width, where that is less
CORNER_SHARE = 0.25
#: years of unevenness along a wall top: the stepped, jagged outline
JAG_YEARS = 7.0
#: metres of footprint per column of wall whose head the fragments below crumble from
COLUMN_M = 1.0


def structural_class(role: str, material: str, building_walls: str) -> str:
    """The material that carries a part: roofs and floors of non-concrete buildings are timber."""
    if role in ("roof", "floor") and building_walls != "concrete" and material not in ("glass", "metal"):
        return "timber"
    return material


def failure_years(rng: np.random.Generator, onset: float, years: float, centres: np.ndarray, tops: np.ndarray,
                  part: np.ndarray, roles: list, materials: list, rates: np.ndarray, durability: float,
                  up: np.ndarray, anchored: np.ndarray, metres: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Year each fragment gives way (inf: never within the timeline) and whether it goes with
    its whole part (roofs, floors: ``True``) or on its own (wall crumbling).

    centres : (n, 3) fragment centroids; tops : (n,) highest point of each along ``up``
    part : (n,) part index; roles, materials : per part (strings); rates : (p,) decay speed
    multipliers (0: never); durability : the building's life multiplier; metres : metres per unit.
    Anchored fragments (on the ground) never crumble on their own.
    """
    n = len(centres)
    year = np.full(n, np.inf)
    whole = np.zeros(n, bool)
    if n == 0:
        return year, whole
    up = np.asarray(up, float)
    h = centres @ up
    # storeys of roofs and floors: rank parts by height, top first
    slabs = [k for k, r in enumerate(roles) if r in ("roof", "floor")]
    part_h = {k: float(h[part == k].mean()) for k in slabs if (part == k).any()}
    roof_year = []
    for role in ("roof", "floor"):
        ks = sorted((k for k in part_h if roles[k] == role), key=lambda k: -part_h[k])
        levels = sorted({round(part_h[k] * metres / 1.5) for k in ks}, reverse=True)
        for k in ks:
            if rates[k] <= 0:
                continue
            median, spread = LIFE[role].get(materials[k], LIFE[role]["masonry"])
            storey = levels.index(round(part_h[k] * metres / 1.5))
            life = (median + STOREY_YEARS * storey) * durability + rng.normal(0.0, spread * 0.5)
            y = onset + max(0.5, life) / rates[k]  # a part's rate speeds all of its ageing
            sel = (part == k) & ~anchored
            year[sel] = y
            whole[sel] = True
            if role == "roof":
                roof_year.append(y)
    # walls and other large parts crumble from the top once the roof is gone
    # years after the onset at which the wall tops are open to the weather
    t_open = (min(roof_year) - onset) if roof_year else LIFE["roof"]["masonry"][0] * durability
    crumble = np.array([r not in ("roof", "floor") for r in roles])[part] & ~anchored
    if crumble.any():
        # corners: the extremes of the building's footprint along its principal axes
        flat = centres - np.outer(h, up)
        c = flat[crumble] - flat[crumble].mean(0)
        _, _, vt = np.linalg.svd(c, full_matrices=False)
        axes = vt[:2] if len(vt) >= 2 else np.eye(3)[:2]
        coords = (flat - flat[crumble].mean(0)) @ axes.T  # (n, 2)
        lo, hi = coords[crumble].min(0), coords[crumble].max(0)
        to_corner = np.minimum(np.abs(coords - lo), np.abs(coords - hi)) * metres  # (n, 2)
        # a small house is not all corner: the braced reach shrinks to a quarter of its width
        reach = max(min(CORNER_M, CORNER_SHARE * float((hi - lo).min()) * metres), 1e-6)
        corner = np.clip(1.0 - np.sqrt((to_corner ** 2).sum(1)) / reach, 0.0, 1.0)
        # a smooth uneven profile along each wall (sum of a few random waves of 1-6 m) plus
        # per-fragment noise: stepped, jagged wall tops
        along = coords @ np.array([1.0, 0.7]) * metres
        wave = np.zeros(n)
        for _ in range(3):
            length = rng.uniform(1.0, 6.0)
            wave += np.sin(2 * np.pi * along / length + rng.uniform(0, 2 * np.pi))
        jag = (wave / 3.0 * 0.5 + 0.5) * JAG_YEARS * 0.7 + rng.uniform(0.0, JAG_YEARS * 0.3, n)
        rate = np.array([CRUMBLE.get(m, CRUMBLE["masonry"]) for m in materials])[part]
        depth = np.maximum(_wall_heads(coords, tops, crumble, metres) - tops, 0.0) * metres  # below the wall head
        t = t_open + (depth / rate * 10.0 + jag + CORNER_YEARS * corner) * durability
        with np.errstate(divide="ignore"):
            y = onset + t / rates[part]
        y[rates[part] <= 0] = np.inf
        year[crumble] = y[crumble]
    year[year > years] = np.inf
    return year, whole


def _wall_heads(coords: np.ndarray, tops: np.ndarray, crumble: np.ndarray, metres: float) -> np.ndarray:
    """(n,) the head of the wall above each fragment: the highest top of the crumbling
    fragments in its column (COLUMN_M squares of the footprint, with their neighbours). A
    gable end crumbles from its peak and the eaves-high walls beside it from their own heads,
    while the walls of a lower storey wait under the ones above them."""
    from scipy.ndimage import maximum_filter

    cell = np.floor(coords * metres / COLUMN_M).astype(np.int64)
    cell -= cell[crumble].min(0)
    shape = cell[crumble].max(0) + 1
    grid = np.full(tuple(shape), -np.inf)
    np.maximum.at(grid, (cell[crumble, 0], cell[crumble, 1]), tops[crumble])
    grid = maximum_filter(grid, size=3, mode="nearest")
    cell = np.clip(cell, 0, shape - 1)
    return grid[cell[:, 0], cell[:, 1]]
