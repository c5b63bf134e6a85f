"""Growth curves and vegetation sampling: pure numpy, no USD."""

from __future__ import annotations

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

#: New plants: (name, final height in metres (min, max), years to grow to it, share on ground,
#: share on rubble).
PLANTS = (
    ("Grass", (0.2, 0.45), 2.0, 0.60, 0.45),
    ("Bush", (0.5, 1.2), 6.0, 0.28, 0.35),
    ("Sapling", (1.5, 3.5), 15.0, 0.12, 0.20),
)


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


def plant_scale(years: np.ndarray, birth: np.ndarray, size: np.ndarray, grow_years: np.ndarray) -> np.ndarray:
    """Size of each new plant at each year: 0 until its birth, then a smoothstep up to ``size``.

    years : (k,); birth, size, grow_years : (n,). Returns (k, n) float.
    """
    t = (np.asarray(years, dtype=np.float64)[:, None] - birth[None, :]) / np.maximum(grow_years[None, :], 1e-6)
    t = np.clip(t, 0.0, 1.0)
    return size[None, :] * t * t * (3.0 - 2.0 * t)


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
