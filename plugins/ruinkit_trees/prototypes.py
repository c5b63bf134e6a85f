"""The small meshes new vegetation is instanced from: a grass tuft, a bush and a sapling.

Each is built Z up, one metre tall, its base at the origin, with per-vertex colours; the
processor turns it to the stage's up axis and units.
"""

from __future__ import annotations

import numpy as np


def _merge(parts):
    pts, counts, idx, cols = [], [], [], []
    base = 0
    for p, c, i, col in parts:
        pts.append(p)
        counts.append(c)
        idx.append(np.asarray(i) + base)
        cols.append(np.repeat(np.asarray(col, dtype=float)[None, :], len(p), axis=0))
        base += len(p)
    return np.concatenate(pts), np.concatenate(counts), np.concatenate(idx), np.concatenate(cols)


def _cone(radius: float, z0: float, z1: float, sides: int, color):
    a = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a), np.full(sides, z0)], axis=1)
    pts = np.vstack([ring, [[0, 0, z1]]])
    tip = sides
    idx = np.concatenate([[k, (k + 1) % sides, tip] for k in range(sides)] + [list(range(sides - 1, -1, -1))])
    counts = np.array([3] * sides + [sides])
    return pts, counts, idx, color


def _prism(radius: float, z0: float, z1: float, sides: int, color):
    a = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    lo = np.stack([radius * np.cos(a), radius * np.sin(a), np.full(sides, z0)], axis=1)
    hi = lo + [0, 0, z1 - z0]
    pts = np.vstack([lo, hi])
    idx = np.concatenate([[k, (k + 1) % sides, sides + (k + 1) % sides, sides + k] for k in range(sides)]
                         + [list(range(sides, 2 * sides))])
    counts = np.array([4] * sides + [sides])
    return pts, counts, idx, color


def _blob(radius: float, height: float, z0: float, color, rings: int = 4, sides: int = 7):
    """A closed, squashed sphere (latitude-longitude), base at ``z0``."""
    pts = [[0, 0, z0]]
    for r in range(1, rings):
        phi = np.pi * r / rings
        a = np.linspace(0, 2 * np.pi, sides, endpoint=False) + (r % 2) * np.pi / sides
        z = z0 + height * (1 - np.cos(phi)) / 2
        pts += [[radius * np.sin(phi) * np.cos(t), radius * np.sin(phi) * np.sin(t), z] for t in a]
    pts.append([0, 0, z0 + height])
    pts = np.array(pts)
    top = len(pts) - 1
    idx, counts = [], []
    for k in range(sides):
        idx += [0, 1 + (k + 1) % sides, 1 + k]
        counts.append(3)
    for r in range(rings - 2):
        a0, a1 = 1 + r * sides, 1 + (r + 1) * sides
        for k in range(sides):
            idx += [a0 + k, a0 + (k + 1) % sides, a1 + (k + 1) % sides, a1 + k]
            counts.append(4)
    last = 1 + (rings - 2) * sides
    for k in range(sides):
        idx += [last + k, last + (k + 1) % sides, top]
        counts.append(3)
    return pts, np.array(counts), np.array(idx), color


def grass_tuft():
    """Eight thin blades leaning outwards, one metre tall."""
    parts = []
    for k in range(8):
        a = 2 * np.pi * k / 8 + 0.3 * (k % 2)
        d = np.array([np.cos(a), np.sin(a), 0.0])
        side = np.array([-np.sin(a), np.cos(a), 0.0]) * 0.04
        lean = d * (0.25 + 0.1 * (k % 3))
        h = 0.7 + 0.3 * ((k * 5) % 4) / 3
        p = np.array([-side, side, lean + [0, 0, h]])
        green = (0.25 + 0.05 * (k % 3), 0.45 + 0.05 * (k % 2), 0.15)
        parts.append((p, np.array([3, 3]), np.array([0, 1, 2, 0, 2, 1]), green))  # both sides
    return _merge(parts)


def bush():
    return _merge([_blob(0.6, 1.0, 0.0, (0.18, 0.36, 0.12))])


def sapling():
    return _merge([_prism(0.03, 0.0, 0.55, 5, (0.35, 0.25, 0.15)),
                   _cone(0.3, 0.35, 1.0, 7, (0.2, 0.42, 0.16)),
                   _cone(0.22, 0.6, 1.0, 7, (0.22, 0.46, 0.18))])


BUILDERS = {"Grass": grass_tuft, "Bush": bush, "Sapling": sapling}
