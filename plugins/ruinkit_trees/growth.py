"""Growth curves and vegetation sampling: pure numpy, no USD."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Growth defaults per species: (relative scale gained per year at the start, largest scale).
SPECIES = {
    "generic": (0.03, 2.0),
    "oak": (0.02, 2.5),
    "birch": (0.04, 1.8),
    "pine": (0.03, 2.2),
    "palm": (0.02, 1.5),
    "bush": (0.05, 1.5),
    "shrub": (0.05, 1.5),
}

@dataclass(frozen=True)
class Species:
    """A kind of new plant. Heights follow Chapman-Richards, ``h = H (1 - exp(-k a))^c`` for
    age ``a`` (years), with ``H`` drawn per plant in ``height``; ``width`` is crown width over
    height (drawn per plant). ``delay`` (min, max) is how many years after a site opens up
    the plant arrives (succession: meadow first, then shrubs, pioneers, slower trees);
    ``substrates`` the share of sites of each substrate this species takes."""

    name: str
    layer: str  # "meadow", "shrub" or "tree": one site of each layer holds one plant
    height: tuple[float, float]  # asymptotic height H in metres (min, max)
    k: float
    c: float
    width: tuple[float, float]
    delay: tuple[float, float]
    tilt: float  # largest lean from the vertical (radians)
    pioneer: bool = False


SPECIES_TABLE = (
    Species("Meadow", "meadow", (0.35, 0.8), 0.9, 1.0, (1.2, 2.6), (1.0, 6.0), 0.0),
    Species("Shrub", "shrub", (1.6, 3.6), 0.22, 1.2, (0.7, 1.1), (3.0, 20.0), 0.05),
    Species("Birch", "tree", (14.0, 19.0), 0.035, 1.3, (0.32, 0.45), (4.0, 25.0), 0.06, pioneer=True),
    Species("Willow", "tree", (8.0, 12.0), 0.06, 1.2, (0.55, 0.8), (4.0, 22.0), 0.05, pioneer=True),
    Species("Maple", "tree", (20.0, 25.0), 0.02, 1.4, (0.6, 0.8), (15.0, 40.0), 0.03),
)
SPECIES_INDEX = {s.name: i for i, s in enumerate(SPECIES_TABLE)}
#: prototype variants per species (``<Name>_0``, ``<Name>_1``: shape and colour)
VARIANTS = 2

#: sites per square metre of each layer on each substrate, and which species of the layer
#: take them (shares). Substrates: soil, rubble, floor (a floor open to the sky), edge
#: (a hard surface along its edge or a crack). Hard surfaces elsewhere and roofs get none.
LAYER_DENSITY = {
    "meadow": {"soil": 1.0, "rubble": 1.5, "floor": 0.8, "edge": 2.5},
    "shrub": {"soil": 0.06, "rubble": 0.2, "floor": 0.1, "edge": 0.06},
    "tree": {"soil": 0.025, "rubble": 0.06, "floor": 0.04, "edge": 0.015},
}
TREE_SHARES = {  # (Birch, Willow, Maple)
    "soil": (0.45, 0.25, 0.30), "rubble": (0.6, 0.3, 0.1), "floor": (0.65, 0.35, 0.0), "edge": (0.8, 0.2, 0.0),
}
#: a floor farther than this above the lowest ground carries meadow and shrubs, no trees
TREE_FLOOR_HEIGHT = 1.5


def plant_height(age: np.ndarray, h_max: np.ndarray, k: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Chapman-Richards height at ``age`` (0 before birth); arrays broadcast."""
    a = np.maximum(np.asarray(age, dtype=np.float64), 0.0)
    return h_max * (1.0 - np.exp(-k * a)) ** c


def species_of(name: str, authored: str | None) -> str:
    """The species of a tree: its authored ``ruin:growth:species``, else a word of its name."""
    if authored and authored in SPECIES:
        return authored
    text = name.lower()
    for word in SPECIES:
        if word != "generic" and word in text:
            return word
    return authored or "generic"


def tree_scale(years: np.ndarray, rate: float, max_scale: float) -> np.ndarray:
    """Scale of a grown tree at each year: starts at 1 with slope ``rate`` and saturates at
    ``maxScale`` (``1 + (m - 1)(1 - exp(-rate t / (m - 1)))``); never decreases.

    years : (k,) float >= 0. Returns (k,) float.
    """
    years = np.maximum(np.asarray(years, dtype=np.float64), 0.0)
    room = float(max_scale) - 1.0
    if room <= 0 or rate <= 0:
        return np.ones_like(years)
    return 1.0 + room * (1.0 - np.exp(-float(rate) * years / room))


def sample_on_triangles(tris: np.ndarray, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``count`` points uniformly over triangles (t, 3, 3). Returns (points (count, 3), triangle index)."""
    if count <= 0 or not len(tris):
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    e1, e2 = tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    area = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)
    total = area.sum()
    if total <= 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    which = rng.choice(len(tris), size=count, p=area / total)
    u, v = rng.random(count), rng.random(count)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    pts = tris[which, 0] + u[:, None] * e1[which] + v[:, None] * e2[which]
    return pts, which


def triangle_areas(tris: np.ndarray) -> np.ndarray:
    return 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)


def triangle_normals(tris: np.ndarray) -> np.ndarray:
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)
